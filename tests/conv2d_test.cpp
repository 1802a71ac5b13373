// conv2d: the Eigen reference against a direct 7-loop convolution in double,
// and (below) the Vulkan shader against the reference.
#include "conv2d.h"

#include <gtest/gtest.h>

#include <random>
#include <string>
#include <vector>

#include "error.h"
#include "op_harness.h"
#include "ops_random.h"

namespace scalehp {
namespace {

using testing::random_matrix;
using testing::random_vector;

struct ConvCase {
  int C, H, W, O, kh, kw;
  Conv2dParams p;
  std::string name() const {
    return "C" + std::to_string(C) + " H" + std::to_string(H) + " W" + std::to_string(W) + " O" +
           std::to_string(O) + " k" + std::to_string(kh) + "x" + std::to_string(kw) + " s" +
           std::to_string(p.stride_y) + "," + std::to_string(p.stride_x) + " pad t" +
           std::to_string(p.pad_top) + " l" + std::to_string(p.pad_left) + " b" +
           std::to_string(p.pad_bottom) + " r" + std::to_string(p.pad_right);
  }
};

Conv2dParams stride_pad(int s, int pad) { return {s, s, pad, pad, pad, pad}; }
// Swin's patch embedding: stride 4, zero pad at the right/bottom to a multiple of 4.
Conv2dParams swin_patch(int H, int W) { return {4, 4, 0, 0, (4 - H % 4) % 4, (4 - W % 4) % 4}; }

const ConvCase kCases[] = {
    {7, 5, 9, 3, 1, 1, stride_pad(1, 0)},      // 1×1, input projection
    {43, 7, 7, 9, 1, 1, stride_pad(1, 0)},     //
    {5, 9, 11, 7, 3, 3, stride_pad(2, 1)},     // 3×3 stride 2, the 4th level
    {3, 8, 7, 4, 3, 3, stride_pad(2, 1)},      //
    {3, 13, 10, 6, 4, 4, swin_patch(13, 10)},  // patch embed with right/bottom pad
    {3, 16, 12, 5, 4, 4, swin_patch(16, 12)},  // no pad needed
    {2, 6, 8, 3, 2, 3, {1, 2, 1, 0, 0, 2}},    // asymmetric everything
    {1, 1, 1, 1, 1, 1, stride_pad(1, 0)},      // smallest
};

RowMatrix direct_conv(const RowMatrix& x, int H, int W, const RowMatrix& w, int kh, int kw, const Vector& b,
                      const Conv2dParams& p) {
  const Conv2dShape s = conv2d_shape(int(x.rows()), H, W, int(w.rows()), kh, kw, p);
  RowMatrix y(s.O, Eigen::Index(s.Ho) * s.Wo);
  for (int o = 0; o < s.O; ++o)
    for (int oy = 0; oy < s.Ho; ++oy)
      for (int ox = 0; ox < s.Wo; ++ox) {
        double acc = b[o];
        for (int c = 0; c < s.C; ++c)
          for (int ky = 0; ky < kh; ++ky)
            for (int kx = 0; kx < kw; ++kx) {
              const int iy = oy * p.stride_y - p.pad_top + ky, ix = ox * p.stride_x - p.pad_left + kx;
              if (iy < 0 || iy >= H || ix < 0 || ix >= W) continue;
              acc += double(w(o, (c * kh + ky) * kw + kx)) * x(c, iy * W + ix);
            }
        y(o, oy * s.Wo + ox) = float(acc);
      }
  return y;
}

TEST(Conv2dReference, MatchesDirectConvolution) {
  for (const ConvCase& c : kCases) {
    SCOPED_TRACE(c.name() + " seed " + std::to_string(testing::test_seed()));
    const RowMatrix x = random_matrix(c.C, c.H * c.W);
    const RowMatrix w = random_matrix(c.O, c.C * c.kh * c.kw);
    const Vector b = random_vector(c.O);
    const RowMatrix ref = conv2d_reference(x, c.H, c.W, w, c.kh, c.kw, b, c.p);
    // Same sums in a different order: fp32 rounding only.
    EXPECT_LT(testing::max_rel_error(ref, direct_conv(x, c.H, c.W, w, c.kh, c.kw, b, c.p)), 1e-5);
  }
}

TEST(Conv2dReference, OutputSizes) {
  // Swin-T patch embedding of a 1280×960 image: 320×240.
  const Conv2dShape s = conv2d_shape(3, 960, 1280, 96, 4, 4, swin_patch(960, 1280));
  EXPECT_EQ(s.Ho, 240);
  EXPECT_EQ(s.Wo, 320);
  const Conv2dShape odd = conv2d_shape(3, 13, 10, 96, 4, 4, swin_patch(13, 10));
  EXPECT_EQ(odd.Ho, 4);
  EXPECT_EQ(odd.Wo, 3);
  const Conv2dShape s2 = conv2d_shape(768, 15, 20, 256, 3, 3, stride_pad(2, 1));
  EXPECT_EQ(s2.Ho, 8);
  EXPECT_EQ(s2.Wo, 10);
  EXPECT_THROW(conv2d_shape(3, 2, 2, 4, 3, 3, stride_pad(1, 0)), InputError);
  EXPECT_THROW(conv2d_shape(3, 8, 8, 4, 3, 3, stride_pad(0, 1)), InputError);
}

// ---- Vulkan vs the Eigen reference ----

// Bound 1e-4: each output is a dot product of length C·kh·kw (GEMM-like), summed
// in another order than Eigen's GEMM. Measured errors are ~1e-7.
constexpr double kBound = 1e-4;

TEST(Conv2d, MatchesReference) {
  using test::Case;
  const std::vector<Case> cases = {
      {{{7, 5, 9}, {3, 7, 1, 1}, {3}}, {}},                                           // 1×1
      {{{43, 7, 13}, {9, 43, 1, 1}, {9}}, {}},                                        //
      {{{5, 9, 11}, {7, 5, 3, 3}, {7}}, {{"stride", "2"}, {"pad", "1"}}},             // 3×3/2, the 4th level
      {{{3, 43, 30}, {17, 3, 3, 3}, {17}}, {{"stride", "2"}, {"pad", "1"}}},          //
      {{{3, 13, 10}, {6, 3, 4, 4}, {6}}, {{"stride", "4"}, {"pad_to_stride", "1"}}},  // patch embed, padded
      {{{3, 16, 12}, {96, 3, 4, 4}, {96}}, {{"stride", "4"}, {"pad_to_stride", "1"}}},
      {{{2, 6, 8}, {3, 2, 2, 3}, {3}}, {{"pad", "2"}}},  // odd kernel, wide pad
      {{{1, 1, 1}, {1, 1, 1, 1}, {1}}, {}},
      // Token-major maps [H*W, C] (the backbone's layout), H and W as attributes.
      {{{43 * 7, 12}, {9, 12, 3, 3}, {9}}, {{"stride", "2"}, {"pad", "1"}, {"H", "43"}, {"W", "7"}}},
      {{{15 * 20, 64}, {17, 64, 3, 3}, {17}}, {{"stride", "2"}, {"pad", "1"}, {"H", "15"}, {"W", "20"}}},
      {{{5 * 9, 8}, {7, 8, 1, 1}, {7}}, {{"H", "5"}, {"W", "9"}}},
      {{{13 * 10, 4}, {6, 4, 4, 4}, {6}},
       {{"stride", "4"}, {"pad_to_stride", "1"}, {"H", "13"}, {"W", "10"}}},
  };
  for (const Case& c : cases) EXPECT_TRUE(test::parity("conv2d", c, kBound, testing::test_seed()));
}

// The CPU op computes token-major maps without transposing them: cols
// [Ho·Wo, C·kh·kw] · wᵀ, or the map itself for a pointwise kernel. It must
// give the reference's values on the transposed map to the bit.
TEST(Conv2d, TokenMajorCpuPathIsTheReferenceBitForBit) {
  std::mt19937 rng(testing::test_seed());
  struct TokenCase {
    int C, H, W, O, kh, kw, stride, pad, pad_to_stride;
  };
  for (const TokenCase& c : std::vector<TokenCase>{{12, 43, 7, 9, 3, 3, 2, 1, 0},
                                                   {64, 15, 20, 17, 1, 1, 1, 0, 0},
                                                   {4, 13, 10, 6, 4, 4, 4, 0, 1},
                                                   {5, 6, 8, 3, 2, 3, 1, 2, 0},
                                                   {96, 23, 31, 40, 1, 1, 2, 0, 0}}) {
    SCOPED_TRACE("C " + std::to_string(c.C) + " kernel " + std::to_string(c.kh) + "x" + std::to_string(c.kw));
    Attrs attrs;
    attrs.set("stride", c.stride)
        .set("pad", c.pad)
        .set("pad_to_stride", c.pad_to_stride)
        .set("H", c.H)
        .set("W", c.W);
    const HostTensor x = test::random_tensor({int64_t(c.H) * c.W, c.C}, rng),
                     w = test::random_tensor({c.O, c.C, c.kh, c.kw}, rng),
                     b = test::random_tensor({c.O}, rng);
    const HostTensor got = test::reference("conv2d", {x, w, b}, attrs)[0];
    Conv2dParams p{c.stride, c.stride, c.pad, c.pad, c.pad, c.pad};
    if (c.pad_to_stride)
      p.pad_bottom += (c.stride - c.H % c.stride) % c.stride,
          p.pad_right += (c.stride - c.W % c.stride) % c.stride;
    const RowMatrix map = Eigen::Map<const RowMatrix>(x.f32(), int64_t(c.H) * c.W, c.C).transpose();
    const RowMatrix want =
        conv2d_reference(map, c.H, c.W, Eigen::Map<const RowMatrix>(w.f32(), c.O, c.C * c.kh * c.kw), c.kh,
                         c.kw, Eigen::Map<const Vector>(b.f32(), c.O), p)
            .transpose();
    ASSERT_EQ(got.numel(), want.size());
    for (int64_t i = 0; i < got.numel(); ++i) ASSERT_EQ(got.f32()[i], want.data()[i]) << "element " << i;
  }
}

TEST(Conv2d, BadShapesAreInputErrors) {
  using test::Case;
  EXPECT_THROW(test::parity("conv2d", Case{{{3, 8, 8}, {4, 2, 3, 3}, {4}}}, kBound),
               InputError);  // C mismatch
  EXPECT_THROW(test::parity("conv2d", Case{{{3, 2, 2}, {4, 3, 3, 3}, {4}}}, kBound),
               InputError);  // kernel too big
  EXPECT_THROW(test::parity("conv2d", Case{{{3, 8, 8}, {4, 3, 3, 3}, {5}}}, kBound), InputError);  // bias
  EXPECT_THROW(test::parity("conv2d", Case{{{3, 8, 8}, {4, 3, 3, 3}, {4}}, {{"stride", "0"}}}, kBound),
               InputError);
}

}  // namespace
}  // namespace scalehp
