// Sine position embeddings: hand-computed values of the Eigen references, and
// (below) the Vulkan shaders against them.
#include "pos_sine.h"

#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <utility>
#include <vector>

#include "error.h"
#include "op_harness.h"
#include "ops_random.h"

namespace scalehp {
namespace {

constexpr double kTwoPi = 6.283185307179586;

TEST(PosSineReference, FeatureMapValues) {
  const int H = 3, W = 5;
  const RowMatrix pos = pos_sine2d_reference(H, W);  // 128 per axis, temperature 20
  ASSERT_EQ(pos.rows(), H * W);
  ASSERT_EQ(pos.cols(), 256);
  // Token (1, 3): y = 2/(3+1e-6)·2π, x = 4/(5+1e-6)·2π.
  const double y = 2 / (3 + 1e-6) * kTwoPi, x = 4 / (5 + 1e-6) * kTwoPi;
  const int t = 1 * W + 3;
  EXPECT_NEAR(pos(t, 0), std::sin(y), 1e-6);  // pos_y first, sin at even
  EXPECT_NEAR(pos(t, 1), std::cos(y), 1e-6);  // cos at odd, same frequency
  EXPECT_NEAR(pos(t, 10), std::sin(y / std::pow(20.0, 10 / 128.0)), 1e-6);
  EXPECT_NEAR(pos(t, 11), std::cos(y / std::pow(20.0, 10 / 128.0)), 1e-6);
  EXPECT_NEAR(pos(t, 128), std::sin(x), 1e-6);  // then pos_x
  EXPECT_NEAR(pos(t, 255), std::cos(x / std::pow(20.0, 126 / 128.0)), 1e-6);
  // The last row/column sit just below 2π (normalized cumsum): sin ≈ 0, cos ≈ 1.
  EXPECT_NEAR(pos(H * W - 1, 0), 0.0, 1e-5);
  EXPECT_NEAR(pos(H * W - 1, 129), 1.0, 1e-6);
}

TEST(PosSineReference, BoxValuesInYXWHOrder) {
  RowMatrix boxes(2, 4);
  boxes << 0.1f, 0.2f, 0.3f, 0.4f, 0.9f, 0.5f, 0.05f, 0.7f;
  const RowMatrix pos = pos_sine_boxes_reference(boxes);  // temperature 10000
  ASSERT_EQ(pos.cols(), 512);
  const int order[4] = {1, 0, 2, 3};
  for (int n = 0; n < 2; ++n)
    for (int c = 0; c < 4; ++c)
      for (int k : {0, 2, 64, 126}) {
        const double a = double(boxes(n, order[c])) * kTwoPi / std::pow(10000.0, k / 128.0);
        EXPECT_NEAR(pos(n, c * 128 + k), std::sin(a), 1e-6);
        EXPECT_NEAR(pos(n, c * 128 + k + 1), std::cos(a), 1e-6);
      }
  // 2-d references: (y, x).
  const RowMatrix pos2 = pos_sine_boxes_reference(boxes.leftCols(2));
  ASSERT_EQ(pos2.cols(), 256);
  EXPECT_NEAR(pos2(0, 0), std::sin(0.2 * kTwoPi), 1e-6);
  EXPECT_NEAR(pos2(0, 128), std::sin(0.1 * kTwoPi), 1e-6);
  EXPECT_THROW(pos_sine_boxes_reference(RowMatrix::Zero(2, 3)), InputError);
}

// The references compute each divisor T^(k/F) once per call; every value must
// still be the float of sin or cos of v / pow(T, k/F), bit for bit.
TEST(PosSineReference, EveryValueIsTheDirectFormulaBitForBit) {
  std::mt19937 rng(testing::test_seed());
  std::uniform_real_distribution<float> u(0.f, 1.f);
  for (const auto& [feats, temperature] :
       std::vector<std::pair<int, float>>{{128, 10000.f}, {32, 10000.f}, {6, 20.f}}) {
    RowMatrix boxes(37, 4);
    for (Eigen::Index i = 0; i < boxes.size(); ++i) boxes.data()[i] = u(rng);
    const RowMatrix pos = pos_sine_boxes_reference(boxes, feats, temperature);
    const int order[4] = {1, 0, 2, 3};
    for (Eigen::Index n = 0; n < boxes.rows(); ++n)
      for (int c = 0; c < 4; ++c)
        for (int k = 0; k < feats; k += 2) {
          const double a =
              double(boxes(n, order[c])) * kTwoPi / std::pow(double(temperature), double(k) / feats);
          ASSERT_EQ(pos(n, c * feats + k), float(std::sin(a)))
              << "box " << n << " coordinate " << c << " k " << k;
          ASSERT_EQ(pos(n, c * feats + k + 1), float(std::cos(a)))
              << "box " << n << " coordinate " << c << " k " << k;
        }
    const int H = 7, W = 3;
    const RowMatrix map = pos_sine2d_reference(H, W, feats, temperature);
    for (int i = 0; i < H; ++i)
      for (int j = 0; j < W; ++j)
        for (int k = 0; k < feats; k += 2) {
          const double d = std::pow(double(temperature), double(k) / feats);
          const double y = (i + 1) / (H + 1e-6) * kTwoPi / d, x = (j + 1) / (W + 1e-6) * kTwoPi / d;
          ASSERT_EQ(map(i * W + j, k), float(std::sin(y)));
          ASSERT_EQ(map(i * W + j, feats + k + 1), float(std::cos(x)));
        }
  }
}

// ---- Vulkan vs the Eigen reference ----

// Bound 2e-6 (values are in [-1, 1], so relative = absolute): the shader
// rounds the angle v·f to fp32 (≤ 2π: 4.8e-7) and its own sin/cos adds a
// few ulp; the reference works in double. PyTorch's fp32 version carries the
// same angle rounding.
constexpr double kBound = 2e-6;

TEST(PosSine2d, MatchesReference) {
  using test::Case;
  for (const Case& c : std::vector<Case>{{{{1, 1, 1}}, {}},
                                         {{{3, 7, 43}}, {}},
                                         {{{256, 15, 20}}, {}},
                                         {{{2, 30, 1}}, {{"feats", "64"}, {"temperature", "10000"}}}})
    EXPECT_TRUE(test::parity("pos_sine2d", c, kBound, testing::test_seed()));
}

// Feature counts that are not multiples of 8 (the shaders' table rows): 2, 6, 20, 36.
TEST(PosSine, FeatureCountsOffTheTableRows) {
  using test::Case;
  for (const char* f : {"2", "6", "20", "36"}) {
    SCOPED_TRACE(std::string("feats ") + f);
    EXPECT_TRUE(test::parity("pos_sine2d", Case{{{5, 3, 7}}, {{"feats", f}}}, kBound));
    EXPECT_TRUE(test::parity("pos_sine_boxes", Case{{{43, 4}}, {{"feats", f}}}, kBound));
    EXPECT_TRUE(
        test::parity("pos_sine_boxes", Case{{{9, 2}}, {{"feats", f}, {"temperature", "20"}}}, kBound));
  }
}

TEST(PosSineBoxes, MatchesReference) {
  using test::Case;
  for (const Case& c : std::vector<Case>{{{{1, 2}}, {}},
                                         {{{43, 4}}, {}},
                                         {{{900, 4}}, {}},
                                         {{{7, 2}}, {{"feats", "32"}, {"temperature", "20"}}}})
    EXPECT_TRUE(test::parity("pos_sine_boxes", c, kBound, testing::test_seed()));
  EXPECT_THROW(test::parity("pos_sine_boxes", Case{{{5, 3}}}, kBound), InputError);
}

}  // namespace
}  // namespace scalehp
