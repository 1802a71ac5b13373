#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
// linear with the weight pre-packed at load time (OpDef::pack) into
// wp[k, n] = w[n, k], n padded with zeros to a multiple of 4 only (the packed
// copy is the weight's only copy on the device, so it stays as small as the
// weight). Lanes run along n and read consecutive vec4 texels of wp; lanes
// past the last column read the last one again (clamped once, outside the k
// loop) and store nothing. x is read as vec4 along k (the same address in
// every lane), and each invocation keeps a TM x (4 * TN4) register tile. No
// shared memory.
#include "gelu.glsl"

layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int TM = 8;
layout(constant_id = 2) const int TN4 = 2;

layout(binding = 0) uniform samplerBuffer X;     // [M,K], K % 4 == 0, RGBA32F
layout(binding = 1) uniform samplerBuffer Wp;    // [K,Np], RGBA32F
layout(binding = 2) uniform samplerBuffer Bias;  // [N]
layout(binding = 3) uniform samplerBuffer R;     // [M,N] residual
layout(binding = 4) writeonly buffer Y { float y[]; };

layout(push_constant) uniform Push {
  int M, N, K, Np4;
  int act;    // 0 none, 1 relu, 2 gelu
  int flags;  // 1: bias, 2: residual
} p;

void main() {
  const int WG = int(gl_WorkGroupSize.x);
  const int lane = int(gl_LocalInvocationID.x);
  const int c0 = int(gl_WorkGroupID.x) * WG * TN4 + lane;  // first vec4 column of this lane
  const int m0 = int(gl_WorkGroupID.y) * TM;
  const int K4 = p.K / 4;

  int xrow[TM];
  [[unroll]] for (int i = 0; i < TM; ++i) xrow[i] = min(m0 + i, p.M - 1) * K4;

  vec4 acc[TM][TN4];
  [[unroll]] for (int i = 0; i < TM; ++i)
    [[unroll]] for (int j = 0; j < TN4; ++j) acc[i][j] = vec4(0.0);

  int col[TN4];  // vec4 column of wp per tile column, clamped into the matrix
  [[unroll]] for (int j = 0; j < TN4; ++j) col[j] = min(c0 + j * WG, p.Np4 - 1);

  int wk = 0;  // first texel of row k of wp
  for (int k4 = 0; k4 < K4; ++k4) {
    vec4 a[TM];
    [[unroll]] for (int i = 0; i < TM; ++i) a[i] = texelFetch(X, xrow[i] + k4);
    [[unroll]] for (int kk = 0; kk < 4; ++kk) {
      [[unroll]] for (int j = 0; j < TN4; ++j) {
        vec4 b = texelFetch(Wp, wk + col[j]);
        [[unroll]] for (int i = 0; i < TM; ++i) acc[i][j] = fma(vec4(a[i][kk]), b, acc[i][j]);
      }
      wk += p.Np4;
    }
  }

  [[unroll]] for (int j = 0; j < TN4; ++j) {
    const int nb = (c0 + j * WG) * 4;
    [[unroll]] for (int c = 0; c < 4; ++c) {
      const int n = nb + c;
      if (n >= p.N) break;
      const float b = (p.flags & 1) != 0 ? texelFetch(Bias, n).x : 0.0;
      [[unroll]] for (int i = 0; i < TM; ++i) {
        const int m = m0 + i;
        if (m >= p.M) break;
        float v = acc[i][j][c] + b;
        if (p.act == 1) v = max(v, 0.0);
        else if (p.act == 2) v = scalehp_gelu(v);
        if ((p.flags & 2) != 0) v += texelFetch(R, m * p.N + n).x;
        y[m * p.N + n] = v;
      }
    }
  }
}
