#version 450
#extension GL_GOOGLE_include_directive : require
// Multi-scale deformable attention (SPEC §4), the portable buffer-gather path.
//
// One invocation per (query, head) accumulates the head's D channels over the
// L·P samples. value [S, M·D] is read as an RGBA32F texel buffer, D/4 texels
// per corner. Bilinear sampling with zero padding and align_corners=False:
// h = y·H − 0.5, w = x·W − 0.5, a sample counts when h > −1, w > −1, h < H,
// w < W, and corners outside the map add nothing.
//
// MODE 0 (op msdeform_attn): loc [Lq, M·L·P·2] normalized (x, y) and weights
//   [Lq, M·L·P] are given.
// MODE 1 / 2 (op msdeform_sample, inside the module): raw sampling offsets
//   [Lq, M·L·P·2], raw attention logits [Lq, M·L·P] (softmax over each head's
//   L·P here) and the references [Lq, R, 2] (MODE 1: ref + offset/(W, H)) or
//   [Lq, R, 4] (MODE 2: ref_xy + offset/P · ref_wh · 0.5), R = L (one per
//   level) or 1 (the same for every level).
// The level shapes (H, W) are read from the device ([L, 2] int32), level l
// starting at token Σ_{k<l} H_k·W_k. The CPU backend refuses shapes that do
// not cover S; here the first level whose size is not positive or that would
// end past S adds nothing, nor does any after it (their starts are unknown),
// so that the shader never reads outside value (level_fits).
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int HEAD_DIM = 32;  // multiple of 4
layout(constant_id = 2) const int MODE = 0;
const int D4 = HEAD_DIM / 4;

layout(set = 0, binding = 0) uniform samplerBuffer VALUE;
layout(set = 0, binding = 1) readonly buffer Shapes { int shapes[]; };   // [L, 2] as (H, W)
layout(set = 0, binding = 2) readonly buffer Loc { float loc[]; };       // loc or offsets
layout(set = 0, binding = 3) readonly buffer Weight { float weight[]; }; // weights or logits
layout(set = 0, binding = 4) readonly buffer Ref { float ref_pts[]; };   // MODE 1, 2
layout(set = 0, binding = 5) writeonly buffer Out { vec4 out4[]; };

layout(push_constant) uniform Params {
  int Lq, M, L, P, S;
  int ref_levels;  // R: 1 or L
  // Row strides of loc and weight, and the column where weight's row starts:
  // one [Lq, 3·M·L·P] tensor (offsets, then logits) is bound to both.
  int loc_stride, weight_stride, weight_col;
} pc;

#include "msdeform_levels.glsl"

void main() {
  const int id = int(gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x + gl_GlobalInvocationID.x);
  if (id >= pc.Lq * pc.M) return;
  const int q = id / pc.M, m = id % pc.M;
  const int LP = pc.L * pc.P;
  const int lbase = q * pc.loc_stride + m * LP * 2;              // (x, y) of (q, m)'s first sample
  const int base = q * pc.weight_stride + pc.weight_col + m * LP;  // its weight
  const int row4 = pc.M * D4;

  // Softmax over the head's L·P logits (modes 1, 2).
  float wmax = 0.0, winv = 1.0;
  if (MODE != 0) {
    wmax = weight[base];
    for (int k = 1; k < LP; ++k) wmax = max(wmax, weight[base + k]);
    float sum = 0.0;
    for (int k = 0; k < LP; ++k) sum += exp(weight[base + k] - wmax);
    winv = 1.0 / sum;
  }

  vec4 acc[D4];
  for (int t = 0; t < D4; ++t) acc[t] = vec4(0);

  int start = 0;
  for (int l = 0; l < pc.L; ++l) {
    const int Hl = shapes[2 * l], Wl = shapes[2 * l + 1];
    if (!level_fits(Hl, Wl, pc.S - start)) break;
    const int level_start = start;
    start += Hl * Wl;
    float rx = 0.0, ry = 0.0, rw = 0.0, rh = 0.0;
    const int r = q * pc.ref_levels + (pc.ref_levels == 1 ? 0 : l);
    if (MODE == 1) {
      rx = ref_pts[r * 2];
      ry = ref_pts[r * 2 + 1];
    } else if (MODE == 2) {
      rx = ref_pts[r * 4];
      ry = ref_pts[r * 4 + 1];
      rw = ref_pts[r * 4 + 2];
      rh = ref_pts[r * 4 + 3];
    }
    for (int p = 0; p < pc.P; ++p) {
      const int k = l * pc.P + p;
      float x = loc[lbase + 2 * k], y = loc[lbase + 2 * k + 1];
      float a = weight[base + k];
      if (MODE == 1) {
        x = rx + x / float(Wl);
        y = ry + y / float(Hl);
      } else if (MODE == 2) {
        x = rx + x / float(pc.P) * rw * 0.5;
        y = ry + y / float(pc.P) * rh * 0.5;
      }
      if (MODE != 0) a = exp(a - wmax) * winv;
      const float h = y * float(Hl) - 0.5, w = x * float(Wl) - 0.5;
      if (!(h > -1.0 && w > -1.0 && h < float(Hl) && w < float(Wl))) continue;
      const int h0 = int(floor(h)), w0 = int(floor(w));
      const float lh = h - float(h0), lw = w - float(w0);
      for (int dy = 0; dy < 2; ++dy) {
        const int yy = h0 + dy;
        if (yy < 0 || yy >= Hl) continue;
        const float wy = dy == 0 ? 1.0 - lh : lh;
        for (int dx = 0; dx < 2; ++dx) {
          const int xx = w0 + dx;
          if (xx < 0 || xx >= Wl) continue;
          const float c = a * wy * (dx == 0 ? 1.0 - lw : lw);
          const int texel = (level_start + yy * Wl + xx) * row4 + m * D4;
          for (int t = 0; t < D4; ++t) acc[t] += c * texelFetch(VALUE, texel + t);
        }
      }
    }
  }
  for (int t = 0; t < D4; ++t) out4[q * row4 + m * D4 + t] = acc[t];
}
