#version 450
// 2-D convolution as an implicit GEMM: out[O, Ho·Wo] = w[O, C·kh·kw] · patches.
//
// Each invocation computes an OT × PT tile: OT output channels (the same for
// the whole workgroup, so weight reads are uniform) × PT consecutive output
// pixels (lanes along pixels, see PERF_NOTES.md). x and w are read as R32F
// texel buffers; taps outside the input read 0 (zero padding).
layout(local_size_x_id = 0) in;
layout(constant_id = 1) const int OT = 8;  // output channels per invocation
layout(constant_id = 2) const int PT = 8;  // output pixels per invocation

layout(set = 0, binding = 0) uniform samplerBuffer X;     // [C, H·W]
layout(set = 0, binding = 1) uniform samplerBuffer Wt;    // [O, C·kh·kw]
layout(set = 0, binding = 2) uniform samplerBuffer Bias;  // [O]
layout(set = 0, binding = 3) writeonly buffer Out { float y[]; };  // [O, Ho·Wo]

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
  const int K = pc.C * pc.kh * pc.kw;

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

  int k = 0;
  for (int c = 0; c < pc.C; ++c) {
    const int xc = c * pc.H * pc.W;
    for (int ky = 0; ky < pc.kh; ++ky)
      for (int kx = 0; kx < pc.kw; ++kx, ++k) {
        float xv[PT];
        for (int p = 0; p < PT; ++p) {
          const int iy = iy0[p] + ky, ix = ix0[p] + kx;
          const bool inside = iy >= 0 && iy < pc.H && ix >= 0 && ix < pc.W;
          xv[p] = inside ? texelFetch(X, xc + iy * pc.W + ix).x : 0.0;
        }
        for (int o = 0; o < OT; ++o) {
          const float wv = texelFetch(Wt, orow[o] + k).x;
          for (int p = 0; p < PT; ++p) acc[o][p] += wv * xv[p];
        }
      }
  }

  for (int o = 0; o < OT; ++o) {
    if (o0 + o >= pc.O) break;
    const float b = texelFetch(Bias, o0 + o).x;
    for (int p = 0; p < PT; ++p)
      if (n0 + p < npix) y[(o0 + o) * npix + n0 + p] = acc[o][p] + b;
  }
}
