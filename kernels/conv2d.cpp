// conv2d: Eigen reference (im2col + GEMM) and Vulkan dispatch.
#include "conv2d.h"

#include <string>

#include "error.h"

namespace scalehp {

Conv2dShape conv2d_shape(int C, int H, int W, int O, int kh, int kw, const Conv2dParams& p) {
  if (C <= 0 || H <= 0 || W <= 0 || O <= 0 || kh <= 0 || kw <= 0)
    throw InputError("conv2d: sizes must be positive (C=" + std::to_string(C) + " H=" +
                     std::to_string(H) + " W=" + std::to_string(W) + " O=" + std::to_string(O) +
                     " kernel " + std::to_string(kh) + "x" + std::to_string(kw) + ")");
  if (p.stride_y <= 0 || p.stride_x <= 0) throw InputError("conv2d: stride must be positive");
  if (p.pad_top < 0 || p.pad_left < 0 || p.pad_bottom < 0 || p.pad_right < 0)
    throw InputError("conv2d: padding must not be negative");
  const int hp = H + p.pad_top + p.pad_bottom, wp = W + p.pad_left + p.pad_right;
  if (hp < kh || wp < kw)
    throw InputError("conv2d: kernel " + std::to_string(kh) + "x" + std::to_string(kw) +
                     " is larger than the padded input " + std::to_string(hp) + "x" +
                     std::to_string(wp));
  return {C, H, W, O, kh, kw, (hp - kh) / p.stride_y + 1, (wp - kw) / p.stride_x + 1};
}

RowMatrix conv2d_reference(const RowMatrix& x, int H, int W, const RowMatrix& w, int kh, int kw,
                           const Vector& b, const Conv2dParams& p) {
  const Conv2dShape s = conv2d_shape(int(x.rows()), H, W, int(w.rows()), kh, kw, p);
  if (x.cols() != Eigen::Index(H) * W) throw InputError("conv2d: x has the wrong number of pixels");
  if (w.cols() != Eigen::Index(s.C) * kh * kw)
    throw InputError("conv2d: w must be [O, C*kh*kw] with C=" + std::to_string(s.C));
  if (b.size() != s.O) throw InputError("conv2d: b must have O=" + std::to_string(s.O) + " values");
  // im2col: row (c, ky, kx), column (oy, ox), the tap x[c, oy·sy − pt + ky, ox·sx − pl + kx].
  RowMatrix cols = RowMatrix::Zero(Eigen::Index(s.C) * kh * kw, Eigen::Index(s.Ho) * s.Wo);
  for (int c = 0; c < s.C; ++c)
    for (int ky = 0; ky < kh; ++ky)
      for (int kx = 0; kx < kw; ++kx) {
        const Eigen::Index row = (Eigen::Index(c) * kh + ky) * kw + kx;
        for (int oy = 0; oy < s.Ho; ++oy) {
          const int iy = oy * p.stride_y - p.pad_top + ky;
          if (iy < 0 || iy >= H) continue;
          for (int ox = 0; ox < s.Wo; ++ox) {
            const int ix = ox * p.stride_x - p.pad_left + kx;
            if (ix >= 0 && ix < W) cols(row, Eigen::Index(oy) * s.Wo + ox) = x(c, Eigen::Index(iy) * W + ix);
          }
        }
      }
  RowMatrix y = w * cols;
  y.colwise() += b;
  return y;
}

}  // namespace scalehp
