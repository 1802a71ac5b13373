#version 450
#extension GL_KHR_shader_subgroup_arithmetic : require
// y = (v - mean(v)) / sqrt(var(v) + eps) * gamma + beta, v = x (+ residual),
// over the last dimension. One row at a time per workgroup of exactly one
// subgroup (KernelDesc::one_subgroup), ROWS rows per workgroup; two passes
// (mean, then the variance of the centred values) for fp32 accuracy on rows
// with a large mean. VEC4 (C % 4 == 0): every binding is read as RGBA32F.
// Row groups: rows below row_end[0] take gamma/beta [0, C), rows from
// row_end[g-1] take [g·C, (g+1)·C).
layout(local_size_x_id = 0) in;
// Rows per workgroup: lavapipe pays ~1 us per workgroup, so each one loops.
layout(constant_id = 1) const int ROWS = 8;
layout(constant_id = 2) const bool VEC4 = true;

layout(binding = 0) uniform samplerBuffer X;      // [M,C]
layout(binding = 1) uniform samplerBuffer Gamma;  // [C]
layout(binding = 2) uniform samplerBuffer Beta;   // [C]
layout(binding = 3) uniform samplerBuffer R;      // [M,C] residual
layout(binding = 4) writeonly buffer Y { float y[]; };
layout(binding = 4) writeonly buffer Y4 { vec4 y4[]; };  // VEC4: rows are whole vec4s

layout(push_constant) uniform Push {
  int M, C;
  int residual;  // 1: add R before normalizing
  float eps;
  int groups;  // 1..4
  ivec4 row_end;
} p;

// Element (VEC4: group of four) i of the flattened input.
vec4 v(int i) {
  vec4 a = VEC4 ? texelFetch(X, i) : vec4(texelFetch(X, i).x, 0.0, 0.0, 0.0);
  if (p.residual != 0) a += VEC4 ? texelFetch(R, i) : vec4(texelFetch(R, i).x, 0.0, 0.0, 0.0);
  return a;
}

void do_row(const int row) {
  const int lane = int(gl_SubgroupInvocationID), step = int(gl_SubgroupSize);
  const int W = VEC4 ? 4 : 1, n = p.C / W, base = row * n;
  int g = 0;
  while (g + 1 < p.groups && row >= p.row_end[g]) ++g;
  const int gbase = g * n;  // this group's gamma and beta
  vec4 s = vec4(0.0);
  for (int c = lane; c < n; c += step) s += v(base + c);
  const float mean = subgroupAdd(s.x + s.y + s.z + s.w) / float(p.C);
  const vec4 mask = VEC4 ? vec4(1.0) : vec4(1.0, 0.0, 0.0, 0.0);
  vec4 q = vec4(0.0);
  for (int c = lane; c < n; c += step) {
    vec4 d = (v(base + c) - mean) * mask;
    q += d * d;
  }
  const float inv = 1.0 / sqrt(subgroupAdd(q.x + q.y + q.z + q.w) / float(p.C) + p.eps);
  for (int c = lane; c < n; c += step) {
    vec4 o = (v(base + c) - mean) * inv * texelFetch(Gamma, gbase + c) + texelFetch(Beta, gbase + c);
    if (VEC4)
      y4[base + c] = o;
    else
      y[base + c] = o.x;
  }
}

void main() {
  const int first = int(gl_WorkGroupID.x + gl_WorkGroupID.y * gl_NumWorkGroups.x) * ROWS;
  for (int row = first; row < min(first + ROWS, p.M); ++row) do_row(row);  // uniform across the workgroup
}
