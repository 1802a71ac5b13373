#version 450
#extension GL_KHR_shader_subgroup_arithmetic : require
// Row softmax of x (+ additive mask) over the last dimension. One row per
// workgroup of exactly one subgroup: subgroupMax, then subgroupAdd of the
// exponentials, then the normalized write. A row whose every entry is -inf
// (fully masked) gives zeros, not NaN (docs/DECISIONS.md).
layout(local_size_x_id = 0) in;
// Rows per workgroup: lavapipe pays ~1 us per workgroup, so each one loops.
layout(constant_id = 1) const int ROWS = 8;

layout(binding = 0) uniform samplerBuffer X;     // [M,N]
layout(binding = 1) uniform samplerBuffer Mask;  // [M,N] or [N]
layout(binding = 2) writeonly buffer Y { float y[]; };

layout(push_constant) uniform Push {
  int M, N;
  int mask;  // 0 none, 1 per row [M,N], 2 broadcast [N]
} p;

float v(int row, int c) {
  float x = texelFetch(X, row * p.N + c).x;
  if (p.mask == 1) x += texelFetch(Mask, row * p.N + c).x;
  else if (p.mask == 2) x += texelFetch(Mask, c).x;
  return x;
}

void do_row(const int row) {
  const int lane = int(gl_SubgroupInvocationID), step = int(gl_SubgroupSize);
  float m = -1.0 / 0.0;
  for (int c = lane; c < p.N; c += step) m = max(m, v(row, c));
  m = subgroupMax(m);
  const int base = row * p.N;
  if (isinf(m) && m < 0.0) {
    for (int c = lane; c < p.N; c += step) y[base + c] = 0.0;
    return;
  }
  float s = 0.0;
  for (int c = lane; c < p.N; c += step) s += exp(v(row, c) - m);
  const float inv = 1.0 / subgroupAdd(s);
  for (int c = lane; c < p.N; c += step) y[base + c] = exp(v(row, c) - m) * inv;
}

void main() {
  const int first = int(gl_WorkGroupID.x + gl_WorkGroupID.y * gl_NumWorkGroups.x) * ROWS;
  for (int row = first; row < min(first + ROWS, p.M); ++row) do_row(row);  // uniform across the workgroup
}
