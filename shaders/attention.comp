#version 450
// Fused multi-head attention: out = softmax(Q·Kᵀ·scale + mask)·V per head.
//
// Each invocation owns QPI consecutive queries of one head and streams every
// key once with an online softmax (running max m, running sum l, running
// output acc), KB keys at a time so that the rescale by exp(m_old − m_new)
// is paid once per block. The 8 lanes of a workgroup take neighbouring query
// blocks of the same head and so read the same K/V texels. Q, K, V are read
// as RGBA32F texel buffers (faster than storage buffers on lavapipe, see
// PERF_NOTES.md); the output is written as vec4.
//
// Layouts: Q [B·Lq, H·D], K and V [B·Lk, H·D] (B independent sequences, one
// per z of the dispatch), head h in columns h·D…h·D+D−1; mask (R32F), shared
// by the batch, [Lq, Lk] (MASK_MODE 1) or [H, Lq, Lk] (MASK_MODE 2). Q and K
// may be one [B·L, 2·H·D] tensor bound to both (each row's q, then its k):
// their row strides and K's first column come as push constants.
// A query whose every score is −∞ gets zeros.
//
// Long key sequences are split (SPLIT 1): invocation x = split·(query blocks)
// + block streams keys split·k_chunk … on, so that the lanes of a workgroup
// take other splits where there are fewer query blocks than lanes, and writes
// its unnormalized output and its (m, l) to PART and ML;
// attention_merge.comp combines the splits. The split
// keeps each invocation's loop iterations far below llvmpipe's limit of 65535
// per invocation, shared by every loop, past which loops stop silently
// (gallivm's LP_MAX_TGSI_LOOP_ITERATIONS), and it spreads few queries over a
// long sequence across the device instead of a handful of invocations.
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int HEAD_DIM = 32;  // multiple of 4
layout(constant_id = 2) const int QPI = 8;        // queries per invocation
layout(constant_id = 3) const int MASK_MODE = 0;  // 0 none, 1 [Lq, Lk], 2 [H·Lq, Lk]
layout(constant_id = 4) const int KB = 4;         // keys per online-softmax block
layout(constant_id = 5) const int SPLIT = 0;      // 1: partial outputs of key splits
const int D4 = HEAD_DIM / 4;

layout(set = 0, binding = 0) uniform samplerBuffer Q;
layout(set = 0, binding = 1) uniform samplerBuffer K;
layout(set = 0, binding = 2) uniform samplerBuffer V;
layout(set = 0, binding = 3) uniform samplerBuffer MASK;
layout(set = 0, binding = 4) writeonly buffer Out { vec4 out4[]; };  // SPLIT: PART [B·splits·Lq, H·D]
layout(set = 0, binding = 5) writeonly buffer ML { vec2 ml[]; };      // SPLIT: (m, l) [B·splits·Lq, H]

layout(push_constant) uniform Params {
  int Lq, Lk, heads;
  float scale;  // log2(e)/√D: scores are kept in base 2 (exp2 is cheaper than exp)
  int q_row4, k_row4, k_col4;  // texels per Q and K row; K's first texel in its row
  int splits, k_chunk;         // key splits and keys per split (1 and Lk without SPLIT)
} pc;

#define NEG_INF uintBitsToFloat(0xff800000u)
const float LOG2E = 1.4426950408889634;

void main() {
  const int head = int(gl_GlobalInvocationID.y);
  const int blocks = (pc.Lq + QPI - 1) / QPI;
  const int split = int(gl_GlobalInvocationID.x) / blocks;
  const int q0 = (int(gl_GlobalInvocationID.x) % blocks) * QPI;
  if (split >= pc.splits || head >= pc.heads) return;
  const int row4 = pc.heads * D4;  // texels per V and output row
  const int batch = int(gl_GlobalInvocationID.z);
  const int kbegin = split * pc.k_chunk, kend = min(pc.Lk, kbegin + pc.k_chunk);
  const int qbase = batch * pc.Lq * pc.q_row4 + head * D4;  // texel of (query 0, head) in this sequence
  const int kbase = batch * pc.Lk * pc.k_row4 + pc.k_col4 + head * D4;
  const int vbase = batch * pc.Lk * row4 + head * D4;
  const int orow0 = (batch * pc.splits + split) * pc.Lq;  // output (or partial) row of query 0
  const int obase = orow0 * row4 + head * D4;

  vec4 q[QPI][D4];
  vec4 acc[QPI][D4];
  float m[QPI], l[QPI];
  for (int i = 0; i < QPI; ++i) {
    const int qi = min(q0 + i, pc.Lq - 1);  // tail rows recompute the last query, never stored
    for (int t = 0; t < D4; ++t) {
      q[i][t] = texelFetch(Q, qbase + qi * pc.q_row4 + t) * pc.scale;
      acc[i][t] = vec4(0);
    }
    m[i] = NEG_INF;
    l[i] = 0.0;
  }

  for (int j0 = kbegin; j0 < kend; j0 += KB) {
    const int nk = min(KB, kend - j0);
    int krow[KB];  // the block's keys (the tail repeats the last key)
    for (int jj = 0; jj < KB; ++jj) krow[jj] = min(j0 + jj, kend - 1);
    // Scores, one head texel at a time: the KB key texels stay in registers
    // while every query's partial dot products take them (the q and partial
    // score arrays live on the stack on llvmpipe, so this ordering pays one
    // load per q texel per KB keys instead of one per key).
    float s[QPI][KB];
    for (int i = 0; i < QPI; ++i)
      for (int jj = 0; jj < KB; ++jj) s[i][jj] = 0.0;
    for (int t = 0; t < D4; ++t) {
      vec4 k[KB];
      for (int jj = 0; jj < KB; ++jj) k[jj] = texelFetch(K, kbase + krow[jj] * pc.k_row4 + t);
      for (int i = 0; i < QPI; ++i)
        for (int jj = 0; jj < KB; ++jj) s[i][jj] += dot(q[i][t], k[jj]);
    }
    float c[QPI];  // rescale of the running output
    for (int i = 0; i < QPI; ++i) {
      for (int jj = 0; jj < KB; ++jj) {
        if (MASK_MODE != 0) {
          const int qi = min(q0 + i, pc.Lq - 1);
          const int mrow = MASK_MODE == 2 ? head * pc.Lq + qi : qi;
          s[i][jj] += LOG2E * texelFetch(MASK, mrow * pc.Lk + krow[jj]).x;
        }
        if (jj >= nk) s[i][jj] = NEG_INF;
      }
      float mb = m[i];
      for (int jj = 0; jj < KB; ++jj) mb = max(mb, s[i][jj]);
      const float base = mb == NEG_INF ? 0.0 : mb;  // keeps exp(−∞ − −∞) out
      c[i] = exp2(m[i] - base);
      m[i] = mb;
      l[i] *= c[i];
      for (int jj = 0; jj < KB; ++jj) {
        s[i][jj] = exp2(s[i][jj] - base);
        l[i] += s[i][jj];
      }
    }
    // Output, one head texel at a time, the same way: KB value texels in
    // registers, each accumulator texel loaded, rescaled, updated KB times and
    // stored once.
    for (int t = 0; t < D4; ++t) {
      vec4 v[KB];
      for (int jj = 0; jj < KB; ++jj) v[jj] = texelFetch(V, vbase + krow[jj] * row4 + t);
      for (int i = 0; i < QPI; ++i) {
        vec4 a = acc[i][t] * c[i];
        for (int jj = 0; jj < KB; ++jj) a += s[i][jj] * v[jj];
        acc[i][t] = a;
      }
    }
  }

  for (int i = 0; i < QPI; ++i) {
    if (q0 + i >= pc.Lq) break;
    const float inv = SPLIT != 0 ? 1.0 : l[i] > 0.0 ? 1.0 / l[i] : 0.0;
    for (int t = 0; t < D4; ++t) out4[obase + (q0 + i) * row4 + t] = acc[i][t] * inv;
    if (SPLIT != 0) ml[(orow0 + q0 + i) * pc.heads + head] = vec2(m[i], l[i]);
  }
}
