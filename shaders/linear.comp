#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// y[m,n] = act(sum_k x[m,k] * w[n,k] + b[n]) + r[m,n]   (w in PyTorch [out,in] layout)
//
// Designed after what is fast on lavapipe (docs/PERF_NOTES): no shared memory,
// x and w read as RGBA32F texel buffers (four k at a time), a TM x TN register
// tile per invocation, a workgroup of one subgroup whose lanes run along n
// (x loads are then the same address in every lane). A lane owns columns
// n0 + j*WG (j < TN), so that its stores interleave with its neighbours'.
// K % 4 != 0 takes the scalar variant (VEC4 = false, R32F views).
//
// Row groups (op linear_groups): rows [row0[g], row0[g] + rows[g]) take
// w's rows [g·N, (g+1)·N) and the bias's [g·N, (g+1)·N). Workgroup rows
// (tiles of TM) never straddle a group: group g has the tiles below
// tile_end[g] (and from tile_end[g-1]). One group is the plain linear.
#include "gelu.glsl"

layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int TM = 8;
layout(constant_id = 2) const int TN = 8;
layout(constant_id = 3) const bool VEC4 = true;

layout(binding = 0) uniform samplerBuffer X;     // [M,K]
layout(binding = 1) uniform samplerBuffer W;     // [N,K]
layout(binding = 2) uniform samplerBuffer Bias;  // [N]
layout(binding = 3) uniform samplerBuffer R;     // [M,N] residual
layout(binding = 4) writeonly buffer Y { float y[]; };

layout(push_constant) uniform Push {
  int M, N, K;
  int act;    // 0 none, 1 relu, 2 gelu
  int flags;  // 1: bias, 2: residual
  int groups;  // 1..4
  ivec4 tile_end, row0, rows;
} p;

void main() {
  const int WG = int(gl_WorkGroupSize.x);
  const int lane = int(gl_LocalInvocationID.x);
  const int n0 = int(gl_WorkGroupID.x) * WG * TN + lane;
  const int tile = int(gl_WorkGroupID.y);
  int g = 0;
  while (g + 1 < p.groups && tile >= p.tile_end[g]) ++g;
  const int m0 = p.row0[g] + (tile - (g == 0 ? 0 : p.tile_end[g - 1])) * TM;
  const int m_end = p.row0[g] + p.rows[g];  // this group's rows end here

  int xrow[TM];
  int wrow[TN];
  [[unroll]] for (int i = 0; i < TM; ++i) xrow[i] = min(m0 + i, m_end - 1);
  [[unroll]] for (int j = 0; j < TN; ++j) wrow[j] = g * p.N + min(n0 + j * WG, p.N - 1);

  float acc[TM][TN];
  [[unroll]] for (int i = 0; i < TM; ++i)
    [[unroll]] for (int j = 0; j < TN; ++j) acc[i][j] = 0.0;

  if (VEC4) {
    const int K4 = p.K / 4;
    [[unroll]] for (int i = 0; i < TM; ++i) xrow[i] *= K4;
    [[unroll]] for (int j = 0; j < TN; ++j) wrow[j] *= K4;
    for (int k = 0; k < K4; ++k) {
      vec4 a[TM];
      [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(X, xrow[i] + k);
      [[unroll]] for (int j = 0; j < TN; ++j) {
        vec4 w = texelFetch(W, wrow[j] + k);
        [[unroll]] for (int i = 0; i < TM; ++i) {
          float s = acc[i][j];
          s = fma(a[i].x, w.x, s);
          s = fma(a[i].y, w.y, s);
          s = fma(a[i].z, w.z, s);
          s = fma(a[i].w, w.w, s);
          acc[i][j] = s;
        }
      }
    }
  } else {
    [[unroll]] for (int i = 0; i < TM; ++i) xrow[i] *= p.K;
    [[unroll]] for (int j = 0; j < TN; ++j) wrow[j] *= p.K;
    for (int k = 0; k < p.K; ++k) {
      float a[TM];
      [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(X, xrow[i] + k).x;
      [[unroll]] for (int j = 0; j < TN; ++j) {
        float w = texelFetch(W, wrow[j] + k).x;
        [[unroll]] for (int i = 0; i < TM; ++i) acc[i][j] = fma(a[i], w, acc[i][j]);
      }
    }
  }

  [[unroll]] for (int j = 0; j < TN; ++j) {
    const int n = n0 + j * WG;
    if (n >= p.N) break;
    const float b = (p.flags & 1) != 0 ? texelFetch(Bias, g * p.N + n).x : 0.0;
    [[unroll]] for (int i = 0; i < TM; ++i) {
      const int m = m0 + i;
      if (m >= m_end) break;
      float v = acc[i][j] + b;
      if (p.act == 1) v = max(v, 0.0);
      else if (p.act == 2) v = scalehp_gelu(v);
      if ((p.flags & 2) != 0) v += texelFetch(R, m * p.N + n).x;
      y[m * p.N + n] = v;
    }
  }
}
