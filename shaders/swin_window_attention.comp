#version 450
// Swin (shifted) window attention on the output of the qkv linear.
//
// qkv [nW·N, 3C] (q | k | v, head-major inside each, N = ws²), out [nW·N, C].
// score(a, b) = q_a·k_b/√D + table[(dy+ws−1)·(2ws−1) + (dx+ws−1), h]
//               + (shift > 0 and region(a) ≠ region(b) ? −100 : 0)
// with (dy, dx) = position of query a − position of key b inside the window,
// and region() the 3×3 split of the padded map at Hp−ws, Hp−shift (rows) and
// Wp−ws, Wp−shift (columns), as the official Swin code builds its mask. The
// mask is computed here, never stored.
//
// Same scheme as attention.comp: each invocation owns QPI queries of one
// (window, head) and streams the window's N keys with an online softmax. A
// workgroup never straddles two windows (7 of its 8 lanes work for a 7×7
// window with QPI 7), so every lane reads the same K/V texels.
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int HEAD_DIM = 32;  // multiple of 4
layout(constant_id = 2) const int QPI = 7;
const int D4 = HEAD_DIM / 4;
const int KB = 4;
const int MAX_WS = 7;  // table of at most 13×13 entries per head (the host checks ws ≤ 7)

layout(set = 0, binding = 0) uniform samplerBuffer QKV;    // RGBA32F
layout(set = 0, binding = 1) uniform samplerBuffer TABLE;  // R32F [(2ws−1)², heads]
layout(set = 0, binding = 2) writeonly buffer Out { vec4 out4[]; };

layout(push_constant) uniform Params {
  int windows, heads, ws, shift, Hp, Wp;
  float scale;
} pc;

#define NEG_INF uintBitsToFloat(0xff800000u)

int region(int v, int size) { return v < size - pc.ws ? 0 : (v < size - pc.shift ? 1 : 2); }

void main() {
  const int N = pc.ws * pc.ws;
  const int blocks = (N + QPI - 1) / QPI;
  const int lanes = int(gl_WorkGroupSize.x);
  const int groups_per_window = (blocks + lanes - 1) / lanes;
  const int head = int(gl_WorkGroupID.y);
  const int win = int(gl_WorkGroupID.x) / groups_per_window;
  const int block = (int(gl_WorkGroupID.x) % groups_per_window) * lanes + int(gl_LocalInvocationID.x);
  const int a0 = block * QPI;
  if (win >= pc.windows || head >= pc.heads || block >= blocks) return;
  const int C4 = pc.heads * D4;
  const int row4 = 3 * C4;
  const int first = win * N;
  const int nWx = pc.Wp / pc.ws;
  const int wy = (win / nWx) * pc.ws, wx = (win % nWx) * pc.ws;
  const int side = 2 * pc.ws - 1;

  // This head's bias table in a private array: lane-varying lookups into it
  // are cheaper than a lane-varying texel fetch per (query, key) pair (the
  // whole op ~15% faster at stage 1 of a 1280px image on lavapipe).
  float tab[(2 * MAX_WS - 1) * (2 * MAX_WS - 1)];
  for (int e = 0; e < side * side; ++e) tab[e] = texelFetch(TABLE, e * pc.heads + head).x;

  vec4 q[QPI][D4];
  vec4 acc[QPI][D4];
  float m[QPI], l[QPI];
  int qy[QPI], qx[QPI], qr[QPI];
  for (int i = 0; i < QPI; ++i) {
    const int a = min(a0 + i, N - 1);  // tail rows recompute the last query, never stored
    for (int t = 0; t < D4; ++t) {
      q[i][t] = texelFetch(QKV, (first + a) * row4 + head * D4 + t) * pc.scale;
      acc[i][t] = vec4(0);
    }
    qy[i] = a / pc.ws;
    qx[i] = a % pc.ws;
    qr[i] = region(wy + qy[i], pc.Hp) * 3 + region(wx + qx[i], pc.Wp);
    m[i] = NEG_INF;
    l[i] = 0.0;
  }

  // Loop order as in attention.comp: per head texel, the block's KB key
  // (value) texels stay in registers while every query takes them, so the
  // stack-resident q, partial scores and outputs are loaded once per block.
  for (int b0 = 0; b0 < N; b0 += KB) {
    int krow[KB];  // first texel of each key's qkv row (the tail repeats the last key)
    for (int bb = 0; bb < KB; ++bb) krow[bb] = (first + min(b0 + bb, N - 1)) * row4 + head * D4;
    float s[QPI][KB];
    for (int i = 0; i < QPI; ++i)
      for (int bb = 0; bb < KB; ++bb) s[i][bb] = 0.0;
    for (int t = 0; t < D4; ++t) {
      vec4 k[KB];
      for (int bb = 0; bb < KB; ++bb) k[bb] = texelFetch(QKV, krow[bb] + C4 + t);
      for (int i = 0; i < QPI; ++i)
        for (int bb = 0; bb < KB; ++bb) s[i][bb] += dot(q[i][t], k[bb]);
    }
    float c[QPI];  // rescale of the running output
    for (int bb = 0; bb < KB; ++bb) {
      const int b = min(b0 + bb, N - 1);
      const int by = b / pc.ws, bx = b % pc.ws;
      const int br = region(wy + by, pc.Hp) * 3 + region(wx + bx, pc.Wp);
      for (int i = 0; i < QPI; ++i) {
        const int idx = (qy[i] - by + pc.ws - 1) * side + (qx[i] - bx + pc.ws - 1);
        s[i][bb] += tab[idx];
        if (pc.shift > 0 && qr[i] != br) s[i][bb] += -100.0;
        if (b0 + bb >= N) s[i][bb] = NEG_INF;
      }
    }
    for (int i = 0; i < QPI; ++i) {
      float mb = m[i];
      for (int bb = 0; bb < KB; ++bb) mb = max(mb, s[i][bb]);
      c[i] = exp(m[i] - mb);
      m[i] = mb;
      l[i] *= c[i];
      for (int bb = 0; bb < KB; ++bb) {
        s[i][bb] = exp(s[i][bb] - mb);
        l[i] += s[i][bb];
      }
    }
    for (int t = 0; t < D4; ++t) {
      vec4 v[KB];
      for (int bb = 0; bb < KB; ++bb) v[bb] = texelFetch(QKV, krow[bb] + 2 * C4 + t);
      for (int i = 0; i < QPI; ++i) {
        vec4 o = acc[i][t] * c[i];
        for (int bb = 0; bb < KB; ++bb) o += s[i][bb] * v[bb];
        acc[i][t] = o;
      }
    }
  }

  for (int i = 0; i < QPI; ++i) {
    if (a0 + i >= N) break;
    const float inv = 1.0 / l[i];
    for (int t = 0; t < D4; ++t) out4[(first + a0 + i) * C4 + head * D4 + t] = acc[i][t] * inv;
  }
}
