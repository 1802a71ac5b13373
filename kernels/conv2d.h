#pragma once
// conv2d: 2-D convolution of one image x[C,H,W] with weights w[O,C,kh,kw]
// (PyTorch layout) and bias b[O]; any kernel size, stride and zero padding,
// padding per side so that Swin's "pad right/bottom to a multiple of 4" is
// one call.
#include "eigen_types.h"

namespace scalehp {

struct Conv2dParams {
  int stride_y = 1, stride_x = 1;
  int pad_top = 0, pad_left = 0, pad_bottom = 0, pad_right = 0;
};

struct Conv2dShape {
  int C, H, W;    // input
  int O, kh, kw;  // weights
  int Ho, Wo;     // output
};

// Checks the sizes and computes the output size; throws InputError when the
// kernel does not fit the padded input or a stride/padding is invalid.
Conv2dShape conv2d_shape(int C, int H, int W, int O, int kh, int kw, const Conv2dParams& p);

// x: [C, H·W]; w: [O, C·kh·kw]; b: [O]. Returns [O, Ho·Wo].
// im2col followed by one GEMM: every output is b[o] + Σ_{c,ky,kx} w·x with
// out-of-map taps reading 0. x and w are read in place.
RowMatrix conv2d_reference(const ConstRowsRef& x, int H, int W, const ConstRowsRef& w, int kh, int kw,
                           const Vector& b, const Conv2dParams& p);

}  // namespace scalehp
