#version 450
#extension GL_KHR_shader_subgroup_arithmetic : require
// Row softmax of x (+ additive mask) over the last dimension. One row at a
// time per workgroup of exactly one subgroup, ROWS rows per workgroup:
// subgroupMax, then subgroupAdd of the exponentials, then the normalized
// write. A row whose every entry is -inf (fully masked) gives zeros, not NaN
// (docs/DECISIONS.md). VEC4 (N % 4 == 0): reads and writes whole vec4s.
// PER_LANE (short rows, N <= 16): each lane does a whole row alone, ROWS rows
// per lane, so that a workgroup covers ROWS·lanes rows instead of ROWS.
layout(local_size_x_id = 0) in;
// Rows per workgroup: lavapipe pays ~1 us per workgroup, so each one loops.
layout(constant_id = 1) const int ROWS = 8;
layout(constant_id = 2) const bool VEC4 = true;
layout(constant_id = 3) const bool PER_LANE = false;

layout(binding = 0) uniform samplerBuffer X;     // [M,N]
layout(binding = 1) uniform samplerBuffer Mask;  // [M,N] or [N]
layout(binding = 2) writeonly buffer Y { float y[]; };
layout(binding = 2) writeonly buffer Y4 { vec4 y4[]; };

layout(push_constant) uniform Push {
  int M, N;
  int mask;  // 0 none, 1 per row [M,N], 2 broadcast [N]
} p;

const float NEG_INF = -1.0 / 0.0;

// Group c (four elements with VEC4) of row `row`; padding lanes are -inf.
vec4 v(int row, int c, int n) {
  vec4 x = VEC4 ? texelFetch(X, row * n + c) : vec4(texelFetch(X, row * n + c).x, NEG_INF, NEG_INF, NEG_INF);
  if (p.mask != 0) {
    int i = p.mask == 1 ? row * n + c : c;
    x += VEC4 ? texelFetch(Mask, i) : vec4(texelFetch(Mask, i).x, 0.0, 0.0, 0.0);
  }
  return x;
}

// The row's lanes: the whole subgroup, or this lane alone (PER_LANE), and
// their reductions.
float row_max(float x) { return PER_LANE ? x : subgroupMax(x); }
float row_sum(float x) { return PER_LANE ? x : subgroupAdd(x); }

void do_row(const int row) {
  const int lane = PER_LANE ? 0 : int(gl_SubgroupInvocationID), step = PER_LANE ? 1 : int(gl_SubgroupSize);
  const int n = VEC4 ? p.N / 4 : p.N;
  vec4 m4 = vec4(NEG_INF);
  for (int c = lane; c < n; c += step) m4 = max(m4, v(row, c, n));
  const float m = row_max(max(max(m4.x, m4.y), max(m4.z, m4.w)));
  if (isinf(m) && m < 0.0) {
    for (int c = lane; c < n; c += step)
      if (VEC4) y4[row * n + c] = vec4(0.0); else y[row * n + c] = 0.0;
    return;
  }
  vec4 s4 = vec4(0.0);
  for (int c = lane; c < n; c += step) s4 += exp(v(row, c, n) - m);
  const float inv = 1.0 / row_sum(s4.x + s4.y + s4.z + s4.w);
  for (int c = lane; c < n; c += step) {
    vec4 e = exp(v(row, c, n) - m) * inv;
    if (VEC4) y4[row * n + c] = e; else y[row * n + c] = e.x;
  }
}

void main() {
  if (PER_LANE) {
    const int group = int(gl_WorkGroupID.x + gl_WorkGroupID.y * gl_NumWorkGroups.x);
    const int lanes = int(gl_WorkGroupSize.x);
    for (int r = 0; r < ROWS; ++r) {
      const int row = (group * ROWS + r) * lanes + int(gl_LocalInvocationID.x);
      if (row < p.M) do_row(row);
    }
    return;
  }
  const int first = int(gl_WorkGroupID.x + gl_WorkGroupID.y * gl_NumWorkGroups.x) * ROWS;
  for (int row = first; row < min(first + ROWS, p.M); ++row) do_row(row);  // uniform across the workgroup
}
