#version 450
// 2-D convolution of a token-major map, x[H·W, C] → y[Ho·Wo, O] (the layout
// of the backbone's outputs), as an implicit GEMM like conv2d.comp: each
// invocation computes OT output channels (uniform across the workgroup) × PT
// consecutive output pixels (lanes along pixels). x is read as RGBA32F texels,
// 4 channels per fetch (C % 4 == 0); w[O, C, kh, kw] and b as R32F.
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int OT = 8;
layout(constant_id = 2) const int PT = 8;

layout(set = 0, binding = 0) uniform samplerBuffer X;     // [H·W, C/4] vec4
layout(set = 0, binding = 1) uniform samplerBuffer Wt;    // [O, C·kh·kw]
layout(set = 0, binding = 2) uniform samplerBuffer Bias;  // [O]
layout(set = 0, binding = 3) writeonly buffer Out { float y[]; };  // [Ho·Wo, O]

layout(push_constant) uniform Params {
  int C, H, W, O;
  int kh, kw, sy, sx;
  int pad_top, pad_left, Ho, Wo;
} pc;

void main() {
  const int n0 = int(gl_GlobalInvocationID.x) * PT;
  const int o0 = int(gl_GlobalInvocationID.y) * OT;
  const int npix = pc.Ho * pc.Wo;
  if (n0 >= npix || o0 >= pc.O) return;
  const int C4 = pc.C / 4, khw = pc.kh * pc.kw, K = pc.C * khw;

  int iy0[PT], ix0[PT];
  for (int p = 0; p < PT; ++p) {
    const int n = min(n0 + p, npix - 1);  // tail pixels recompute the last one, never stored
    iy0[p] = (n / pc.Wo) * pc.sy - pc.pad_top;
    ix0[p] = (n % pc.Wo) * pc.sx - pc.pad_left;
  }
  int orow[OT];
  for (int o = 0; o < OT; ++o) orow[o] = min(o0 + o, pc.O - 1) * K;

  float acc[OT][PT];
  for (int o = 0; o < OT; ++o)
    for (int p = 0; p < PT; ++p) acc[o][p] = 0.0;

  for (int ky = 0; ky < pc.kh; ++ky)
    for (int kx = 0; kx < pc.kw; ++kx) {
      int src[PT];
      for (int p = 0; p < PT; ++p) {
        const int iy = iy0[p] + ky, ix = ix0[p] + kx;
        src[p] = (iy >= 0 && iy < pc.H && ix >= 0 && ix < pc.W) ? (iy * pc.W + ix) * C4 : -1;
      }
      const int tap = ky * pc.kw + kx;
      for (int c4 = 0; c4 < C4; ++c4) {
        vec4 xv[PT];
        for (int p = 0; p < PT; ++p) xv[p] = src[p] >= 0 ? texelFetch(X, src[p] + c4) : vec4(0);
        const int wk = 4 * c4 * khw + tap;  // w[o, 4·c4 + j, ky, kx] = Wt[o·K + (4·c4 + j)·khw + tap]
        for (int o = 0; o < OT; ++o) {
          const vec4 wv = vec4(texelFetch(Wt, orow[o] + wk).x, texelFetch(Wt, orow[o] + wk + khw).x,
                               texelFetch(Wt, orow[o] + wk + 2 * khw).x, texelFetch(Wt, orow[o] + wk + 3 * khw).x);
          for (int p = 0; p < PT; ++p) acc[o][p] += dot(wv, xv[p]);
        }
      }
    }

  for (int o = 0; o < OT; ++o) {
    if (o0 + o >= pc.O) break;
    const float b = texelFetch(Bias, o0 + o).x;
    for (int p = 0; p < PT; ++p)
      if (n0 + p < npix) y[(n0 + p) * pc.O + o0 + o] = acc[o][p] + b;
  }
}
