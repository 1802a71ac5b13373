// groupnorm: properties of the Eigen reference, and (below) the Vulkan shader
// against it.
#include "groupnorm.h"

#include <gtest/gtest.h>

#include <string>

#include "error.h"
#include "op_harness.h"
#include "ops_random.h"

namespace scalehp {
namespace {

using testing::random_matrix;
using testing::random_vector;

TEST(GroupnormReference, GroupsHaveZeroMeanUnitVariance) {
  const int C = 12, H = 7, W = 5, groups = 4;
  // Offset and scaled input: the normalization must remove both.
  const RowMatrix x = (random_matrix(C, H * W, 2.f, 5.f).array() * 3.f).matrix();
  const RowMatrix y = groupnorm_reference(x, Vector::Ones(C), Vector::Zero(C), groups, 1e-5f);
  for (int g = 0; g < groups; ++g) {
    const auto blk = y.middleRows(g * 3, 3).cast<double>();
    EXPECT_NEAR(blk.mean(), 0.0, 1e-6);
    const double var = (blk.array() - blk.mean()).square().mean();
    EXPECT_NEAR(var, 1.0, 1e-4);  // var/(var+eps) with var ≈ 6.75
  }
}

TEST(GroupnormReference, AffinePerChannelAndErrors) {
  const int C = 6, HW = 43;
  const RowMatrix x = random_matrix(C, HW);
  const Vector gamma = random_vector(C), beta = random_vector(C);
  const RowMatrix plain = groupnorm_reference(x, Vector::Ones(C), Vector::Zero(C), 3, 1e-5f);
  const RowMatrix y = groupnorm_reference(x, gamma, beta, 3, 1e-5f);
  for (int c = 0; c < C; ++c)
    for (int i = 0; i < HW; ++i) EXPECT_NEAR(y(c, i), plain(c, i) * gamma[c] + beta[c], 1e-5);
  // One group per channel is InstanceNorm; one group for all is LayerNorm over everything.
  const RowMatrix inst = groupnorm_reference(x, Vector::Ones(C), Vector::Zero(C), C, 0.f);
  EXPECT_NEAR(inst.row(2).mean(), 0.0, 1e-5);
  EXPECT_THROW(groupnorm_reference(x, gamma, beta, 4, 1e-5f), InputError);
  EXPECT_THROW(groupnorm_reference(x, Vector::Ones(C + 1), beta, 3, 1e-5f), InputError);
}

// ---- Vulkan vs the Eigen reference ----

// Bound 1e-5: a normalization. The shader's statistics are fp32 Kahan sums
// (the reference uses double), so the mean and variance carry ~1 ulp each and
// the output ~2 ulp relative to its magnitude.
constexpr double kBound = 1e-5;

TEST(Groupnorm, MatchesReference) {
  using test::Case;
  const std::vector<Case> cases = {
      {{{6, 1, 1}, {6}, {6}}, {{"groups", "3"}}},
      {{{12, 7, 43}, {12}, {12}}, {{"groups", "4"}}},
      {{{256, 15, 20}, {256}, {256}}, {{"groups", "32"}}},  // ScaleHP's 4th level
      {{{64, 43, 30}, {64}, {64}}, {{"groups", "32"}, {"eps", "1e-6"}}},
      {{{7, 13, 1}, {7}, {7}}, {{"groups", "1"}}},
      {{{43, 12}, {12}, {12}}, {{"groups", "4"}}},  // token-major [H*W, C]
      {{{300, 256}, {256}, {256}}, {{"groups", "32"}}},
      {{{1, 6}, {6}, {6}}, {{"groups", "6"}}},
  };
  for (const Case& c : cases) EXPECT_TRUE(test::parity("groupnorm", c, kBound, testing::test_seed()));
}

// Groups of hundreds of thousands of values: the stride-8 level of a 1280-px
// square image (8 channels × 25600 tokens per group), token- and channel-major,
// and a group of every channel. One value per lane and loop pass ran past
// llvmpipe's 65535 loop iterations per invocation here (at 8 lanes from 21845
// passes, i.e. 174760 values; at 4 lanes from half that) and left most of the
// outputs wrong.
TEST(Groupnorm, LargeGroupsMatchReference) {
  using test::Case;
  const std::vector<Case> cases = {
      {{{25600, 256}, {256}, {256}}, {{"groups", "32"}}},
      {{{64, 160, 161}, {64}, {64}}, {{"groups", "8"}}},
      {{{3, 300, 301}, {3}, {3}}, {{"groups", "1"}}},
  };
  for (const Case& c : cases) EXPECT_TRUE(test::parity("groupnorm", c, kBound, testing::test_seed()));
}

TEST(Groupnorm, OffsetInputsKeepTheirPrecision) {
  // Values around 50 with spread 1: E[x²] − E[x]² would lose 3 digits here. Around 1e4 and
  // 1e5 the float mean itself is off by up to 5e-4 and 4e-3, which the deviations carried
  // (7.7e-4 and 4.8e-3 from the reference before they were corrected by its residual).
  std::mt19937 rng(testing::test_seed());
  for (const float offset : {50.f, 1e4f, 1e5f})
    for (const Shape& shape : {Shape{32, 9, 11}, Shape{99, 32}}) {
      SCOPED_TRACE("offset " + std::to_string(offset) + ", " + shape_str(shape));
      HostTensor x = test::random_tensor(shape, rng, offset - 1.f, offset + 1.f);
      const std::vector<HostTensor> in = {x, test::random_tensor({32}, rng), test::random_tensor({32}, rng)};
      const Attrs attrs{{"groups", "8"}};
      EXPECT_LT(test::max_rel_error(test::on_vulkan("groupnorm", in, attrs)[0],
                                    test::reference("groupnorm", in, attrs)[0]),
                kBound);
    }
}

TEST(Groupnorm, TokenMajorEqualsChannelMajor) {
  // The same map as [C, H, W] and as [H*W, C] must normalize identically.
  std::mt19937 rng(testing::test_seed());
  const HostTensor chw = test::random_tensor({8, 5, 7}, rng), g = test::random_tensor({8}, rng),
                   b = test::random_tensor({8}, rng);
  HostTensor hwc({35, 8});
  for (int c = 0; c < 8; ++c)
    for (int t = 0; t < 35; ++t) hwc.f32()[t * 8 + c] = chw.f32()[c * 35 + t];
  const Attrs attrs{{"groups", "2"}};
  const HostTensor want = test::reference("groupnorm", {chw, g, b}, attrs)[0];
  for (const HostTensor& got : {test::reference("groupnorm", {hwc, g, b}, attrs)[0],
                                test::on_vulkan("groupnorm", {hwc, g, b}, attrs)[0]})
    for (int c = 0; c < 8; ++c)
      for (int t = 0; t < 35; ++t) EXPECT_NEAR(got.f32()[t * 8 + c], want.f32()[c * 35 + t], 1e-5);
}

TEST(Groupnorm, BadShapesAreInputErrors) {
  using test::Case;
  EXPECT_THROW(test::parity("groupnorm", Case{{{12, 4, 4}, {12}, {12}}, {{"groups", "5"}}}, kBound),
               InputError);
  EXPECT_THROW(test::parity("groupnorm", Case{{{12, 4, 4}, {11}, {12}}, {{"groups", "4"}}}, kBound),
               InputError);
}

}  // namespace
}  // namespace scalehp
