// softmax, Vulkan vs Eigen. Bound 1e-5 (max-norm relative): the row sum of N
// exponentials is accumulated in a different order (lane partials + subgroup
// tree vs Eigen), and exp differs by a few ulp between libm and the driver.
#include <cmath>

#include "op_harness.h"

using scalehp::Shape;
using scalehp::test::Case;
using scalehp::test::parity;

TEST(Softmax, MatchesReference) {
  for (Shape s : {Shape{1, 1}, Shape{7, 1}, Shape{1, 43}, Shape{43, 7}, Shape{300, 300}, Shape{8, 1000},
                  Shape{2, 3, 257}})
    EXPECT_TRUE(parity("softmax", Case{{s}}, 1e-5));
}

TEST(Softmax, AdditiveMaskPerRowAndBroadcast) {
  EXPECT_TRUE(parity("softmax", Case{{{43, 300}, {43, 300}}}, 1e-5));
  EXPECT_TRUE(parity("softmax", Case{{{300, 43}, {43}}}, 1e-5));
  EXPECT_TRUE(parity("softmax", Case{{{1, 7}, {7}}}, 1e-5));
}

TEST(Softmax, FullyMaskedRowsGiveZerosOnBothBackends) {
  scalehp::HostTensor x({3, 5}), mask({3, 5});
  for (int i = 0; i < 15; ++i) x.f32()[i] = 0.1f * i;
  for (int i = 0; i < 15; ++i) mask.f32()[i] = i < 5 ? -INFINITY : (i % 5 == 0 ? -100.f : 0.f);
  for (auto& y : {scalehp::test::reference("softmax", {x, mask}, {})[0],
                  scalehp::test::on_vulkan("softmax", {x, mask}, {})[0]}) {
    for (int i = 0; i < 5; ++i) EXPECT_EQ(y.f32()[i], 0.f);
    float sum = 0;
    for (int i = 5; i < 10; ++i) sum += y.f32()[i];
    EXPECT_NEAR(sum, 1.f, 1e-6);
    EXPECT_LT(y.f32()[5], 1e-40f);  // -100 mask
  }
}

TEST(Softmax, BadMaskShapeIsAnInputError) {
  EXPECT_THROW(parity("softmax", Case{{{4, 5}, {4}}}, 1e-5), scalehp::InputError);
}
