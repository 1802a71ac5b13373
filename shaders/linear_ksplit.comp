#version 450
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_control_flow_attributes : require
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#extension GL_KHR_shader_subgroup_shuffle : require
// EXPERIMENT: linear with lanes along k. The workgroup is one subgroup of 8
// lanes; it owns a TM x TN output tile (TILES tiles along m, one after the
// other) and every lane sums its own share of k for all TM*TN outputs: with
// SPLIT 0 lane l takes texels k4 = 8c + l (chunks of 32 k), with SPLIT 1 a
// contiguous range of ceil(K4/8) texels. x [M,K] and w [N,K] are both read
// as vec4 along k at lane-varying addresses. The 8 partial sums are then
// reduced: RED 0 reduce-scatter with subgroupShuffleXor (3 stages, each lane
// ends with TM*TN/8 outputs), RED 1 one subgroupAdd per output.
#include "gelu.glsl"

layout(local_size_x_id = 0) in;  // must be 8 (= the subgroup)
layout(constant_id = 1) const int TM = 8;
layout(constant_id = 2) const int TN = 8;
layout(constant_id = 3) const int TILES = 16;
layout(constant_id = 4) const int RED = 0;
layout(constant_id = 5) const int SPLIT = 0;

const int T = TM * TN;
const int PER = T / 8;  // outputs per lane after the reduction

layout(binding = 0) uniform samplerBuffer X;     // [M,K], K % 4 == 0, RGBA32F
layout(binding = 1) uniform samplerBuffer W;     // [N,K], RGBA32F
layout(binding = 2) uniform samplerBuffer Bias;  // [N]
layout(binding = 3) uniform samplerBuffer R;     // [M,N] residual
layout(binding = 4) writeonly buffer Y { float y[]; };

layout(push_constant) uniform Push {
  int M, N, K, Np4;
  int act;    // 0 none, 1 relu, 2 gelu
  int flags;  // 1: bias, 2: residual
} p;

void main() {
  const int lane = int(gl_SubgroupInvocationID);
  const int n0 = int(gl_WorkGroupID.x) * TN;
  const int K4 = p.K / 4;
  const int S = (K4 + 7) / 8;  // SPLIT 1: texels per lane

  int wrow[TN];
  [[unroll]] for (int j = 0; j < TN; ++j) wrow[j] = min(n0 + j, p.N - 1) * K4;

  for (int t = 0; t < TILES; ++t) {
    const int m0 = (int(gl_WorkGroupID.y) * TILES + t) * TM;
    if (m0 >= p.M) break;
    int xrow[TM];
    [[unroll]] for (int i = 0; i < TM; ++i) xrow[i] = min(m0 + i, p.M - 1) * K4;

    float acc[T];
    [[unroll]] for (int o = 0; o < T; ++o) acc[o] = 0.0;

    for (int c = 0; c < S; ++c) {
      const int k4 = SPLIT == 0 ? c * 8 + lane : lane * S + c;
      const bool ok = k4 < K4;
      const int kc = min(k4, K4 - 1);
      vec4 a[TM];
      [[unroll]] for (int i = 0; i < TM; ++i) {
        a[i] = texelFetch(X, xrow[i] + kc);
        a[i] = ok ? a[i] : vec4(0.0);
      }
      [[unroll]] for (int j = 0; j < TN; ++j) {
        const vec4 b = texelFetch(W, wrow[j] + kc);
        [[unroll]] for (int i = 0; i < TM; ++i) {
          float s = acc[i * TN + j];
          s = fma(a[i].x, b.x, s);
          s = fma(a[i].y, b.y, s);
          s = fma(a[i].z, b.z, s);
          s = fma(a[i].w, b.w, s);
          acc[i * TN + j] = s;
        }
      }
    }

    float v[PER];
    if (RED == 0) {
      // Reduce-scatter: at offset d the lane with bit d set keeps the upper
      // half of its live sums, its partner the lower half; after d = 4, 2, 1
      // lane l holds outputs l * PER .. l * PER + PER - 1, fully summed.
      bool hi = (lane & 4) != 0;
      [[unroll]] for (int q = 0; q < T / 2; ++q) {
        const float send = hi ? acc[q] : acc[q + T / 2], keep = hi ? acc[q + T / 2] : acc[q];
        acc[q] = keep + subgroupShuffleXor(send, 4);
      }
      hi = (lane & 2) != 0;
      [[unroll]] for (int q = 0; q < T / 4; ++q) {
        const float send = hi ? acc[q] : acc[q + T / 4], keep = hi ? acc[q + T / 4] : acc[q];
        acc[q] = keep + subgroupShuffleXor(send, 2);
      }
      hi = (lane & 1) != 0;
      [[unroll]] for (int q = 0; q < T / 8; ++q) {
        const float send = hi ? acc[q] : acc[q + T / 8], keep = hi ? acc[q + T / 8] : acc[q];
        v[q] = keep + subgroupShuffleXor(send, 1);
      }
    } else {
      [[unroll]] for (int q = 0; q < PER; ++q) v[q] = 0.0;
      [[unroll]] for (int o = 0; o < T; ++o) {
        const float s = subgroupAdd(acc[o]);
        v[o % PER] = o / PER == lane ? s : v[o % PER];  // o is a constant after unrolling
      }
    }

    [[unroll]] for (int q = 0; q < PER; ++q) {
      const int o = lane * PER + q;
      const int m = m0 + o / TN, n = n0 + o % TN;
      if (m < p.M && n < p.N) {
        float r = v[q];
        if ((p.flags & 1) != 0) r += texelFetch(Bias, n).x;
        if (p.act == 1) r = max(r, 0.0);
        else if (p.act == 2) r = scalehp_gelu(r);
        if ((p.flags & 2) != 0) r += texelFetch(R, m * p.N + n).x;
        y[m * p.N + n] = r;
      }
    }
  }
}
