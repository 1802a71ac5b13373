// conv2d: Eigen reference (im2col + GEMM) and Vulkan dispatch.
#include "conv2d.h"

#include <cstdint>
#include <limits>
#include <string>

#include "dispatch_grid.h"
#include "error.h"
#include "op.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {

Conv2dShape conv2d_shape(int C, int H, int W, int O, int kh, int kw, const Conv2dParams& p) {
  if (C <= 0 || H <= 0 || W <= 0 || O <= 0 || kh <= 0 || kw <= 0)
    throw InputError("conv2d: sizes must be positive (C=" + std::to_string(C) + " H=" + std::to_string(H) +
                     " W=" + std::to_string(W) + " O=" + std::to_string(O) + " kernel " + std::to_string(kh) +
                     "x" + std::to_string(kw) + ")");
  if (p.stride_y <= 0 || p.stride_x <= 0) throw InputError("conv2d: stride must be positive");
  if (p.pad_top < 0 || p.pad_left < 0 || p.pad_bottom < 0 || p.pad_right < 0)
    throw InputError("conv2d: padding must not be negative");
  // In 64 bits: two paddings of 2e9 each fit an int, their sum does not.
  const int64_t hp = int64_t(H) + p.pad_top + p.pad_bottom, wp = int64_t(W) + p.pad_left + p.pad_right;
  if (hp < kh || wp < kw)
    throw InputError("conv2d: kernel " + std::to_string(kh) + "x" + std::to_string(kw) +
                     " is larger than the padded input " + std::to_string(hp) + "x" + std::to_string(wp));
  const int64_t ho = (hp - kh) / p.stride_y + 1, wo = (wp - kw) / p.stride_x + 1;
  const int64_t most = std::numeric_limits<int32_t>::max();
  if (ho > most / O || wo > most / (O * ho))
    throw InputError("conv2d: the output " + std::to_string(O) + "x" + std::to_string(ho) + "x" +
                     std::to_string(wo) + " has more than 2^31 elements");
  return {C, H, W, O, kh, kw, int(ho), int(wo)};
}

RowMatrix conv2d_reference(const ConstRowsRef& x, int H, int W, const ConstRowsRef& w, int kh, int kw,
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

namespace {

// Attributes: stride, pad (every side) and pad_to_stride=1, which adds zero
// rows/columns at the bottom/right until H and W are multiples of the stride
// (Swin's patch embedding: 4×4 stride 4).
Conv2dParams params_of(const Attrs& attrs, int64_t H, int64_t W) {
  const int s = int(attrs.i("stride")), pad = int(attrs.i("pad"));
  Conv2dParams p{s, s, pad, pad, pad, pad};
  if (attrs.i("pad_to_stride") && s > 0) {
    p.pad_bottom += int((s - H % s) % s);
    p.pad_right += int((s - W % s) % s);
  }
  return p;
}

// x is one image [C, H, W] or a token-major map [H·W, C] with the attributes
// H and W (the backbone's layout); the output has the same layout.
bool token_major(const Shape& x) { return x.size() == 2; }

Conv2dShape shape_of(const OpDef& def, const std::vector<Shape>& in, const Attrs& attrs) {
  int64_t C, H, W;
  if (token_major(in[0])) {
    H = attrs.i("H"), W = attrs.i("W");
    if (H <= 0 || W <= 0 || in[0][0] != H * W)
      shape_error(
          def, 0, in[0],
          "[H*W, C] with the attributes H, W (H=" + std::to_string(H) + " W=" + std::to_string(W) + ")");
    C = in[0][1];
  } else {
    if (in[0].size() != 3) shape_error(def, 0, in[0], "[C, H, W] or token-major [H*W, C]");
    C = in[0][0], H = in[0][1], W = in[0][2];
  }
  if (in[1].size() != 4 || in[1][1] != C)
    shape_error(def, 1, in[1], "[O, C, kh, kw] with C=" + std::to_string(C));
  if (in[2] != Shape{in[1][0]}) shape_error(def, 2, in[2], "[O] = [" + std::to_string(in[1][0]) + "]");
  return conv2d_shape(int(C), int(H), int(W), int(in[1][0]), int(in[1][2]), int(in[1][3]),
                      params_of(attrs, H, W));
}

struct ConvPush {
  int32_t C, H, W, O, kh, kw, sy, sx, pad_top, pad_left, Ho, Wo;
};

// 8 output channels × 8 pixels per invocation: a register tile of the size
// PERF_NOTES.md found fastest for GEMM-like shaders (8×4 and smaller lose).
constexpr int kChannelsPerInvocation = 8, kPixelsPerInvocation = 8;

OpDef make_conv2d() {
  OpDef d;
  d.name = "conv2d";
  d.summary =
      "2-D convolution of one image, any kernel/stride, zero padding (pad, or pad_to_stride at bottom/right)";
  d.inputs = {{"x", "C,H,W or H*W,C"}, {"w", "O,C,kh,kw"}, {"b", "O"}};
  d.attrs = {{"stride", "1", "stride in both directions"},
             {"pad", "0", "zero padding on every side"},
             {"pad_to_stride", "0", "1: also pad bottom/right so that H, W become multiples of the stride"},
             {"H", "0", "map height when x is token-major [H*W, C]"},
             {"W", "0", "map width when x is token-major [H*W, C]"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    const Conv2dShape s = shape_of(get_op("conv2d"), in, attrs);
    if (token_major(in[0])) return {{int64_t(s.Ho) * s.Wo, s.O}};
    return {{s.O, s.Ho, s.Wo}};
  };
  d.cpu = [](CpuArgs& a) {
    const HostTensor &x = *a.in[0], &w = *a.in[1];
    const Conv2dShape s = shape_of(get_op("conv2d"), {x.shape, w.shape, a.in[2]->shape}, a.attrs);
    const int64_t HW = int64_t(s.H) * s.W;
    const Conv2dParams p = params_of(a.attrs, s.H, s.W);
    const auto wm = as_matrix(w, s.O, int64_t(s.C) * s.kh * s.kw);
    if (!token_major(x.shape)) {
      store(*a.out[0],
            conv2d_reference(as_matrix(x, s.C, HW), s.H, s.W, wm, s.kh, s.kw, as_vector(*a.in[2]), p));
      return;
    }
    // Token-major map [H·W, C] in, [Ho·Wo, O] out: the same sums as the
    // reference with the product turned around, cols [Ho·Wo, C·kh·kw] · wᵀ,
    // so that neither the map nor the result is transposed. A 1×1 kernel of
    // stride 1 without padding reads the map itself.
    auto out = as_output(*a.out[0], int64_t(s.Ho) * s.Wo, s.O);
    const bool pointwise = s.kh == 1 && s.kw == 1 && p.stride_y == 1 && p.stride_x == 1 && p.pad_top == 0 &&
                           p.pad_left == 0 && p.pad_bottom == 0 && p.pad_right == 0;
    if (pointwise) {
      out = as_matrix(x, HW, s.C) * wm.transpose();
    } else {
      const auto xm = as_matrix(x, HW, s.C);
      RowMatrix cols = RowMatrix::Zero(Eigen::Index(s.Ho) * s.Wo, Eigen::Index(s.C) * s.kh * s.kw);
      for (int oy = 0; oy < s.Ho; ++oy)
        for (int ox = 0; ox < s.Wo; ++ox)
          for (int ky = 0; ky < s.kh; ++ky) {
            const int iy = oy * p.stride_y - p.pad_top + ky;
            if (iy < 0 || iy >= s.H) continue;
            for (int kx = 0; kx < s.kw; ++kx) {
              const int ix = ox * p.stride_x - p.pad_left + kx;
              if (ix < 0 || ix >= s.W) continue;
              const Eigen::Index row = Eigen::Index(oy) * s.Wo + ox, src = Eigen::Index(iy) * s.W + ix;
              for (int c = 0; c < s.C; ++c) cols(row, (Eigen::Index(c) * s.kh + ky) * s.kw + kx) = xm(src, c);
            }
          }
      out = cols * wm.transpose();
    }
    out.rowwise() += as_vector(*a.in[2]).transpose();
  };
  d.vulkan = [](VulkanArgs& a) {
    const Conv2dShape s = shape_of(get_op("conv2d"), {a.in[0].shape, a.in[1].shape, a.in[2].shape}, a.attrs);
    const Conv2dParams p = params_of(a.attrs, s.H, s.W);
    const bool tokens = token_major(a.in[0].shape);
    if (tokens && s.C % 4 != 0)
      throw InputError("conv2d: the Vulkan kernel for token-major maps needs C % 4 == 0, got C=" +
                       std::to_string(s.C));
    // Loop passes of one invocation: channel-major, C × (ky, kx) with their exits; token-major,
    // (ky, kx) × C/4 texels.
    const double loops = tokens ? double(s.kh) * s.kw * (s.C / 4 + 2) + s.kh + 16
                                : double(s.C) * (3 + 2 * s.kh + s.kh * s.kw) + 16;
    check_loop_iterations(
        a.ctx, "conv2d", loops,
        "C=" + std::to_string(s.C) + ", kernel " + std::to_string(s.kh) + "x" + std::to_string(s.kw));
    Kernel& k = a.ctx.kernel({tokens ? "conv2d_tokens" : "conv2d",
                              {tokens ? Binding::texel_vec4() : Binding::texel_float(),
                               Binding::texel_float(), Binding::texel_float(), Binding::storage_out()},
                              sizeof(ConvPush),
                              {8u, uint32_t(kChannelsPerInvocation), uint32_t(kPixelsPerInvocation)}});
    ConvPush push{s.C, s.H, s.W, s.O, s.kh, s.kw, p.stride_y, p.stride_x, p.pad_top, p.pad_left, s.Ho, s.Wo};
    const uint32_t gx = ceil_div(ceil_div(int64_t(s.Ho) * s.Wo, kPixelsPerInvocation), 8);
    const uint32_t gy = ceil_div(s.O, kChannelsPerInvocation);
    if (gx > a.ctx.info().max_workgroup_count[0] || gy > a.ctx.info().max_workgroup_count[1])
      throw InputError("conv2d: output " + std::to_string(s.O) + "x" + std::to_string(s.Ho) + "x" +
                       std::to_string(s.Wo) + " needs more workgroups than the device allows");
    a.seq.dispatch(k, {a.in[0].range, a.in[1].range, a.in[2].range, a.out[0].range}, push, gx, gy, 1,
                   a.label);
  };
  d.flops = [](const std::vector<Shape>& in, const Attrs& attrs) {
    const Conv2dShape s = shape_of(get_op("conv2d"), in, attrs);
    return 2.0 * s.O * double(s.Ho) * s.Wo * s.C * s.kh * s.kw;
  };
  // ScaleHP's convolutions on a 1280×960 image.
  d.bench = {
      {"Swin patch embed 4x4/4, 1280px",
       {{3, 960, 1280}, {96, 3, 4, 4}, {96}},
       {{"stride", "4"}, {"pad_to_stride", "1"}}},
      {"input_proj 1x1, stride-8 level", {{192, 120, 160}, {256, 192, 1, 1}, {256}}, {}},
      {"input_proj 3x3/2, 4th level",
       {{768, 30, 40}, {256, 768, 3, 3}, {256}},
       {{"stride", "2"}, {"pad", "1"}}},
      {"input_proj 3x3/2, 4th level, token-major",
       {{1200, 768}, {256, 768, 3, 3}, {256}},
       {{"stride", "2"}, {"pad", "1"}, {"H", "30"}, {"W", "40"}}},
      {"input_proj 1x1, stride-8 level, token-major",
       {{19200, 192}, {256, 192, 1, 1}, {256}},
       {{"H", "120"}, {"W", "160"}}},
  };
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(conv2d, make_conv2d());

}  // namespace scalehp
