// softmax, Vulkan vs Eigen. Bound 1e-5 (max-norm relative): the row sum of N
// exponentials is accumulated in a different order (lane partials + subgroup
// tree vs Eigen), and exp differs by a few ulp between libm and the driver.
#include <cmath>

#include "op_harness.h"

using scalehp::Shape;
using scalehp::test::Case;
using scalehp::test::parity;

namespace {
// Every probability within 1e-5 of its own value, not only of the row's largest: the
// small ones (e^-60 of the largest, in the far-from-zero logits) are outputs as well.
Case own(Case c) {
  c.elementwise = 1e-5;
  return c;
}
}  // namespace

TEST(Softmax, MatchesReference) {
  for (Shape s : {Shape{1, 1}, Shape{7, 1}, Shape{1, 43}, Shape{43, 7}, Shape{300, 300}, Shape{8, 1000},
                  Shape{2, 3, 257}})
    EXPECT_TRUE(parity("softmax", own(Case{{s}}), 1e-5));
  // Rows of at most 16 go one per lane: row counts around the rows a
  // workgroup covers (8 per lane x 4..16 lanes), vec4 and scalar.
  for (Shape s : {Shape{1, 4}, Shape{5440, 4}, Shape{63, 3}, Shape{64, 16}, Shape{65, 16}, Shape{129, 17},
                  Shape{1000, 1}, Shape{2, 7, 5}, Shape{87041, 4}})
    EXPECT_TRUE(parity("softmax", own(Case{{s}}), 1e-5)) << scalehp::shape_str(s);
}

TEST(Softmax, AdditiveMaskPerRowAndBroadcast) {
  EXPECT_TRUE(parity("softmax", own(Case{{{43, 300}, {43, 300}}}), 1e-5));
  EXPECT_TRUE(parity("softmax", own(Case{{{300, 43}, {43}}}), 1e-5));
  EXPECT_TRUE(parity("softmax", own(Case{{{1, 7}, {7}}}), 1e-5));
  EXPECT_TRUE(parity("softmax", own(Case{{{43, 8}, {8}}}), 1e-5));          // vec4 path, broadcast mask
  EXPECT_TRUE(parity("softmax", own(Case{{{300, 12}, {300, 12}}}), 1e-5));  // a lane per row
  EXPECT_TRUE(parity("softmax", own(Case{{{300, 5}, {5}}}), 1e-5));
  EXPECT_TRUE(parity("softmax", own(Case{{{1300, 40}, {40}}}), 1e-5));
}

TEST(Softmax, FullyMaskedRowsGiveZerosOnBothBackends) {
  for (int64_t n : {5, 8, 17, 20}) {  // scalar and vec4, a lane or a subgroup per row
    scalehp::HostTensor x({3, n}), mask({3, n});
    for (int64_t i = 0; i < 3 * n; ++i) x.f32()[i] = 0.1f * float(i);
    for (int64_t i = 0; i < 3 * n; ++i) mask.f32()[i] = i < n ? -INFINITY : (i % n == 0 ? -100.f : 0.f);
    for (auto& y : {scalehp::test::reference("softmax", {x, mask}, {})[0],
                    scalehp::test::on_vulkan("softmax", {x, mask}, {})[0]}) {
      for (int64_t i = 0; i < n; ++i) EXPECT_EQ(y.f32()[i], 0.f) << "n=" << n;
      float sum = 0;
      for (int64_t i = n; i < 2 * n; ++i) sum += y.f32()[i];
      EXPECT_NEAR(sum, 1.f, 1e-6) << "n=" << n;
      EXPECT_LT(y.f32()[n], 1e-40f);  // -100 mask
    }
  }
}

TEST(Softmax, BadMaskShapeIsAnInputError) {
  EXPECT_THROW(parity("softmax", Case{{{4, 5}, {4}}}, 1e-5), scalehp::InputError);
}

// Logits far from zero, where only the row max subtracted keeps exp finite (e^88 is
// float's limit; these reach 130, or all sit near -200, where every e^x is 0), and masks
// with some (never all) of a row's entries at -inf, per row and broadcast. The shapes
// take the scalar and vec4 paths, a lane and a subgroup per row.
TEST(Softmax, LogitsFarFromZeroAndPartlyInfiniteMasksKeepTheirPrecision) {
  auto logits = [](float scale, float offset) {
    return [=](std::vector<scalehp::HostTensor>& in) {
      for (int64_t i = 0; i < in[0].numel(); ++i) in[0].f32()[i] = in[0].f32()[i] * scale + offset;
      if (in.size() > 1 && in[1].numel() > 0) {
        const int64_t n = in[0].shape.back();
        for (int64_t i = 0; i < in[1].numel(); ++i)
          if ((i % n) % 3 == 1) in[1].f32()[i] = -INFINITY;  // column 0 stays finite in every row
      }
    };
  };
  for (Shape s : {Shape{1, 1}, Shape{7, 43}, Shape{300, 5}, Shape{43, 8}, Shape{64, 16}, Shape{8, 1000}})
    for (float offset : {100.f, -200.f}) {
      SCOPED_TRACE("offset " + std::to_string(offset));
      EXPECT_TRUE(parity("softmax", own(Case{{s}, {}, {}, logits(30.f, offset)}), 1e-5));
      EXPECT_TRUE(parity("softmax", own(Case{{s, s}, {}, {}, logits(30.f, offset)}), 1e-5));
      EXPECT_TRUE(parity("softmax", own(Case{{s, {s.back()}}, {}, {}, logits(30.f, offset)}), 1e-5));
    }
}
