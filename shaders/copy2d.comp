#version 450
// The layout ops (kernels/layout.cpp: transpose, slice, concat, reshape) are
// all one strided 2-D copy: y[dst0 + r·dst_rs + c] = x[src0 + r·src_rs + c·src_cs]
// for r < rows, c < cols, repeated over `batches` with the batch strides
// src_bs, dst_bs (workgroup z). Lanes run along c (contiguous writes); x is
// read as an R32F texel buffer.
layout(local_size_x_id = 0) in;
layout(binding = 0) uniform samplerBuffer X;
layout(binding = 1) writeonly buffer Y { float y[]; };

layout(push_constant) uniform Push {
  uint rows, cols;
  uint src0, src_rs, src_cs;
  uint dst0, dst_rs;
  uint batches, src_bs, dst_bs;
} p;

void main() {
  const uint c = gl_GlobalInvocationID.x;
  if (c >= p.cols) return;
  for (uint b = gl_GlobalInvocationID.z; b < p.batches; b += gl_NumWorkGroups.z) {
    const uint s0 = p.src0 + b * p.src_bs, d0 = p.dst0 + b * p.dst_bs;
    for (uint r = gl_GlobalInvocationID.y; r < p.rows; r += gl_NumWorkGroups.y)
      y[d0 + r * p.dst_rs + c] = texelFetch(X, int(s0 + r * p.src_rs + c * p.src_cs)).x;
  }
}
