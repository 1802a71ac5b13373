// groupnorm: properties of the Eigen reference, and (below) the Vulkan shader
// against it.
#include <gtest/gtest.h>

#include <string>

#include "error.h"
#include "groupnorm.h"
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

}  // namespace
}  // namespace scalehp
