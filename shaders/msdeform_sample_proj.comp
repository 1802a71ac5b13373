#version 450
#extension GL_GOOGLE_include_directive : require
// Deformable attention that samples the module's input and projects after
// (op msdeform_sample_proj, kernels/msdeform_attn.cpp). Bilinear sampling and
// the attention-weighted sum are linear, so for head m
//   Σ_k a_k · bilinear(x·W_mᵀ + b_m)(p_k) = (Σ_k a_k · bilinear(x)(p_k))·W_mᵀ + b_m · Σ_k a_k · β_k
// where β_k is the part of sample k's bilinear weight that falls inside the
// map (zero padding pads the projected value, bias included). With few queries
// on a large memory this replaces value_proj's [S, C] x [C, C] GEMM by
// Lq·M gathers of C channels.
//
// One workgroup per (query, head):
//   1. every lane takes the softmax of the head's L·P logits (same order, same
//      values in every lane), then lanes split the samples and write each
//      one's four corners (token, weight) to shared memory; corners outside
//      the map, and levels that would end past S, get weight 0 and token 0;
//   2. lanes split the C/4 texel columns of x and sum the weighted corners;
//   3. lanes split the D outputs of the head: a dot product of the sampled
//      row with that row of W, plus the bias times the summed corner weights.
// Location formulas and sampling rule as in msdeform_attn.comp (MODE 1: 2-d
// references, MODE 2: 4-d).
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int MODE = 2;  // 1: ref + off/(W, H); 2: ref_xy + off/P · ref_wh · 0.5
layout(constant_id = 2) const int LP = 16;   // L·P samples per head
layout(constant_id = 3) const int C4 = 16;   // texels per input row (C / 4)

layout(set = 0, binding = 0) uniform samplerBuffer X;  // [S, C] module input, RGBA32F
layout(set = 0, binding = 1) readonly buffer Shapes { int shapes[]; };  // [L, 2] as (H, W)
layout(set = 0, binding = 2) readonly buffer Off { float off[]; };      // [Lq, M·L·P·2] (see below)
layout(set = 0, binding = 3) readonly buffer Logit { float logit[]; };  // [Lq, M·L·P]
layout(set = 0, binding = 4) readonly buffer Ref { float ref_pts[]; };  // [Lq, R, 2|4]
layout(set = 0, binding = 5) uniform samplerBuffer Wt;                  // [M·D, C] value_proj.weight
layout(set = 0, binding = 6) readonly buffer Bias { float bias[]; };    // [M·D]
layout(set = 0, binding = 7) writeonly buffer Out { float y[]; };       // [Lq, M·D]

layout(push_constant) uniform Params {
  int Lq, M, L, P, S;
  int ref_levels;  // R: 1 or L
  int D;
  // Row strides of the offsets and logits, and the column where a logits row
  // starts: one [Lq, 3·M·L·P] tensor (offsets, then logits) is bound to both.
  int off_stride, logit_stride, logit_col;
} pc;

shared int corner_token[4 * LP];
shared float corner_weight[4 * LP];
shared vec4 sampled[C4];

#include "msdeform_levels.glsl"

void main() {
  const int WG = int(gl_WorkGroupSize.x);
  const int lane = int(gl_LocalInvocationID.x);
  const int id = int(gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x);
  if (id >= pc.Lq * pc.M) return;  // the same for the whole workgroup
  const int q = id / pc.M, m = id % pc.M;
  const int obase = q * pc.off_stride + m * LP * 2;                // (x, y) of (q, m)'s first sample
  const int base = q * pc.logit_stride + pc.logit_col + m * LP;    // its logit

  float wmax = logit[base];
  for (int k = 1; k < LP; ++k) wmax = max(wmax, logit[base + k]);
  float sum = 0.0;
  for (int k = 0; k < LP; ++k) sum += exp(logit[base + k] - wmax);
  const float winv = 1.0 / sum;

  for (int k = lane; k < LP; k += WG) {
    const int l = k / pc.P;
    // Level l adds nothing when it or a level before it has a size that is not positive or
    // that ends past S (as in msdeform_attn.comp: never a read outside the input).
    int start = 0;
    bool level_ok = true;
    for (int i = 0; i <= l && level_ok; ++i) {
      const int h = shapes[2 * i], w = shapes[2 * i + 1];
      level_ok = level_fits(h, w, pc.S - start);
      if (level_ok && i < l) start += h * w;
    }
    const int Hl = shapes[2 * l], Wl = shapes[2 * l + 1];
    const int r = q * pc.ref_levels + (pc.ref_levels == 1 ? 0 : l);
    float x = off[obase + 2 * k], yv = off[obase + 2 * k + 1];
    if (MODE == 1) {
      x = ref_pts[r * 2] + x / float(Wl);
      yv = ref_pts[r * 2 + 1] + yv / float(Hl);
    } else {
      x = ref_pts[r * 4] + x / float(pc.P) * ref_pts[r * 4 + 2] * 0.5;
      yv = ref_pts[r * 4 + 1] + yv / float(pc.P) * ref_pts[r * 4 + 3] * 0.5;
    }
    const float a = exp(logit[base + k] - wmax) * winv;
    const float h = yv * float(Hl) - 0.5, w = x * float(Wl) - 0.5;
    const bool inside = level_ok && h > -1.0 && w > -1.0 && h < float(Hl) && w < float(Wl);
    const float hf = floor(h), wf = floor(w);
    const int h0 = int(hf), w0 = int(wf);
    const float lh = h - hf, lw = w - wf;
    for (int c = 0; c < 4; ++c) {
      const int dy = c >> 1, dx = c & 1;
      const int yy = h0 + dy, xx = w0 + dx;
      const bool ok = inside && yy >= 0 && yy < Hl && xx >= 0 && xx < Wl;
      const float cw = (dy == 1 ? lh : 1.0 - lh) * (dx == 1 ? lw : 1.0 - lw);
      corner_token[4 * k + c] = ok ? start + yy * Wl + xx : 0;
      corner_weight[4 * k + c] = ok ? a * cw : 0.0;
    }
  }
  barrier();

  for (int t = lane; t < C4; t += WG) {
    vec4 acc = vec4(0.0);
    for (int i = 0; i < 4 * LP; ++i)  // the same corner in every lane: a uniform branch
      if (corner_weight[i] != 0.0) acc += corner_weight[i] * texelFetch(X, corner_token[i] * C4 + t);
    sampled[t] = acc;
  }
  barrier();

  float wsum = 0.0;
  for (int i = 0; i < 4 * LP; ++i) wsum += corner_weight[i];
  for (int k = lane; k < pc.D; k += WG) {
    const int o = m * pc.D + k;
    float acc = 0.0;
    for (int t = 0; t < C4; ++t) acc += dot(sampled[t], texelFetch(Wt, o * C4 + t));
    y[q * pc.M * pc.D + o] = acc + wsum * bias[o];
  }
}
