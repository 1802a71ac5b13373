#version 450
// The layout ops (kernels/layout.cpp: transpose, slice, concat, reshape) are
// all one strided 2-D copy: y[dst0 + r·dst_rs + c] = x[src0 + r·src_rs + c·src_cs]
// for r < rows, c < cols. Lanes run along c (contiguous writes); x is read as
// an R32F texel buffer.
layout(local_size_x_id = 0) in;
layout(binding = 0) uniform samplerBuffer X;
layout(binding = 1) writeonly buffer Y { float y[]; };

layout(push_constant) uniform Push {
  uint rows, cols;
  uint src0, src_rs, src_cs;
  uint dst0, dst_rs;
} p;

void main() {
  const uint c = gl_GlobalInvocationID.x;
  if (c >= p.cols) return;
  for (uint r = gl_GlobalInvocationID.y; r < p.rows; r += gl_NumWorkGroups.y)
    y[p.dst0 + r * p.dst_rs + c] = texelFetch(X, int(p.src0 + r * p.src_rs + c * p.src_cs)).x;
}
