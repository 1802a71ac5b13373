#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// linear with the weight pre-packed at load time (OpDef::pack in
// kernels/linear.cpp): w transposed and cut into panels of WG * TN4 vec4
// columns, one per workgroup, each stored k-major ([K, width] texels, the last
// panel only as wide as what is left of the Np4 = ceil(N / 4) texel columns),
// so that a workgroup streams one contiguous block. The packed copy is as
// small as the weight (N padded to a multiple of 4 only). Lanes run along n
// and read consecutive vec4 texels of their panel; lanes past the last column
// read the last one again (clamped once, outside the k loop) and store
// nothing. x is read as vec4 along k (the same address in every lane), and
// each invocation keeps a TM x (4 * TN4) register tile. No shared memory. The
// activation and the bias/residual flags are specialization constants: the
// epilogue of an unused one costs nothing.
#include "gelu.glsl"

layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int TM = 8;
layout(constant_id = 2) const int TN4 = 2;
layout(constant_id = 3) const int ACT = 0;    // 0 none, 1 relu, 2 gelu
layout(constant_id = 4) const int FLAGS = 0;  // 1: bias, 2: residual

layout(binding = 0) uniform samplerBuffer X;     // [M,K], K % 4 == 0, RGBA32F
layout(binding = 1) uniform samplerBuffer Wp;    // panels (see above), RGBA32F
layout(binding = 2) uniform samplerBuffer Bias;  // [N]
layout(binding = 3) uniform samplerBuffer R;     // [M,N] residual
layout(binding = 4) writeonly buffer Y { float y[]; };

float activate(float v) {
  if (ACT == 1) return max(v, 0.0);
  if (ACT == 2) return scalehp_gelu(v);
  return v;
}

layout(push_constant) uniform Push {
  int M, N, K, Np4;
} p;

void main() {
  const int WG = int(gl_WorkGroupSize.x);
  const int lane = int(gl_LocalInvocationID.x);
  const int P4 = WG * TN4;                        // texel columns of a full panel
  const int panel = int(gl_WorkGroupID.x);        // one panel of wp per workgroup column
  const int c0 = panel * P4 + lane;               // first texel column of y of this lane
  const int m0 = int(gl_WorkGroupID.y) * TM;
  const int K4 = p.K / 4;

  int xrow[TM];
  [[unroll]] for (int i = 0; i < TM; ++i) xrow[i] = min(m0 + i, p.M - 1) * K4;

  vec4 acc[TM][TN4];
  [[unroll]] for (int i = 0; i < TM; ++i)
    [[unroll]] for (int j = 0; j < TN4; ++j) acc[i][j] = vec4(0.0);

  const int width = min(P4, p.Np4 - panel * P4);  // texel columns of this panel
  int col[TN4];  // texel of wp per tile column in row 0 of the panel, clamped into it
  [[unroll]] for (int j = 0; j < TN4; ++j) col[j] = panel * P4 * p.K + min(lane + j * WG, width - 1);

  // Loop order, for llvmpipe: the TM x TN4 accumulators never fit in
  // registers (they live on the stack), so each tile column j takes its four
  // k-steps of w first (16 lanes-wide values, kept in registers) and then
  // updates every accumulator four times in a row: one stack load and store
  // per four multiply-adds instead of one per multiply-add (1.3x faster than
  // k-step outer, docs/DECISIONS.md). The summation order over k is unchanged.
  int wk = 0;  // first texel of row k of the panel
  for (int k4 = 0; k4 < K4; ++k4) {
    vec4 a[TM];
    [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(X, xrow[i] + k4);
    [[unroll]] for (int j = 0; j < TN4; ++j) {
      vec4 b[4];
      [[unroll]] for (int kk = 0; kk < 4; ++kk) b[kk] = texelFetch(Wp, wk + kk * width + col[j]);
      [[unroll]] for (int i = 0; i < TM; ++i) {
        vec4 s = acc[i][j];
        [[unroll]] for (int kk = 0; kk < 4; ++kk) s = fma(vec4(a[i][kk]), b[kk], s);
        acc[i][j] = s;
      }
    }
    wk += 4 * width;
  }

  [[unroll]] for (int j = 0; j < TN4; ++j) {
    const int nb = (c0 + j * WG) * 4;
    [[unroll]] for (int c = 0; c < 4; ++c) {
      const int n = nb + c;
      if (n >= p.N) break;
      const float b = (FLAGS & 1) != 0 ? texelFetch(Bias, n).x : 0.0;
      [[unroll]] for (int i = 0; i < TM; ++i) {
        const int m = m0 + i;
        if (m >= p.M) break;
        float v = activate(acc[i][j][c] + b);
        if ((FLAGS & 2) != 0) v += texelFetch(R, m * p.N + n).x;
        y[m * p.N + n] = v;
      }
    }
  }
}
