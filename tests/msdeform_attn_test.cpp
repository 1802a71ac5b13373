// msdeform_attn: a hand-computed case for the core, the location formulas of
// the module, and (below) the Vulkan shaders against the Eigen reference.
#include <gtest/gtest.h>

#include <string>

#include "error.h"
#include "msdeform_attn.h"
#include "ops_random.h"

namespace scalehp {
namespace {

// Two levels: 2×3 (tokens 0..5) and 1×1 (token 6); one head, D = 2, P = 4.
// value[t] = (t+1, 10·(t+1)).
struct HandCase {
  std::vector<LevelShape> levels{{2, 3}, {1, 1}};
  RowMatrix value, loc, weights;
  HandCase() : value(7, 2), loc(1, 2 * 4 * 2), weights(1, 2 * 4) {
    for (int t = 0; t < 7; ++t) value.row(t) << float(t + 1), 10.f * (t + 1);
    loc << /* level 0 */
        2.5f / 3, 0.75f,  // on the centre of pixel (1, 2): exactly token 5
        1.2f, 0.5f,       // outside the map (w = 3.1 ≥ W): nothing
        0.f, 0.f,         // on the top-left border (h = w = −0.5): ¼ of token 0
        1.f, 0.75f,       // on the right border (w = 2.5, h = 1): ½ of token 5
        /* level 1 */
        0.5f, 0.5f,     // the single pixel's centre
        0.75f, 0.5f,    // w = 0.25: ¾ of the pixel, the right neighbour is outside
        -0.6f, 0.5f,    // w = −1.1 ≤ −1: not sampled
        0.5f, 1.f;      // h = 0.5: ½ of the pixel
    weights << 0.5f, 0.3f, 0.2f, 0.4f, 0.1f, 0.2f, 0.9f, 0.3f;
  }
};

TEST(MsDeformAttnReference, HandComputedSamples) {
  HandCase c;
  const RowMatrix out = msdeform_attn_reference(c.value, c.levels, 1, 4, c.loc, c.weights);
  // level 0: 0.5·v5 + 0 + 0.2·¼·v0 + 0.4·½·v5 = (3 + 0.05 + 1.2)·(1, 10)
  // level 1: 0.1·v6 + 0.2·¾·v6 + 0 + 0.3·½·v6 = 0.4·v6 = (2.8, 28)
  ASSERT_EQ(out.rows(), 1);
  ASSERT_EQ(out.cols(), 2);
  EXPECT_NEAR(out(0, 0), 4.25f + 2.8f, 1e-5);
  EXPECT_NEAR(out(0, 1), 42.5f + 28.f, 1e-4);
}

TEST(MsDeformAttnReference, HeadsAreIndependentAndHeadMajor) {
  // Two heads sampling the same places: head 1's value is head 0's times −2.
  HandCase c;
  RowMatrix value(7, 4), loc(1, 32), weights(1, 16);
  value << c.value, -2 * c.value;
  loc << c.loc, c.loc;
  weights << c.weights, c.weights;
  const RowMatrix out = msdeform_attn_reference(value, c.levels, 2, 4, loc, weights);
  EXPECT_NEAR(out(0, 2), -2 * 7.05f, 1e-5);
  EXPECT_NEAR(out(0, 3), -2 * 70.5f, 1e-4);
  EXPECT_THROW(msdeform_attn_reference(value.topRows(6), c.levels, 2, 4, loc, weights), InputError);
  EXPECT_THROW(msdeform_attn_reference(value, c.levels, 2, 3, loc, weights), InputError);
}

TEST(MsDeformAttnReference, LocationFormulas) {
  const std::vector<LevelShape> levels{{4, 8}, {2, 4}};
  // One head, two levels, one point: offsets (x, y) per level.
  RowMatrix offsets(1, 4);
  offsets << 1.f, -2.f, 3.f, 1.f;
  RowMatrix ref2(1, 4);
  ref2 << 0.5f, 0.5f, 0.25f, 0.75f;
  const RowMatrix loc2 = msdeform_locations_reference(offsets, ref2, 2, levels, 1, 1);
  // 2-d: ref + offset / (W_l, H_l)
  EXPECT_FLOAT_EQ(loc2(0, 0), 0.5f + 1.f / 8);
  EXPECT_FLOAT_EQ(loc2(0, 1), 0.5f - 2.f / 4);
  EXPECT_FLOAT_EQ(loc2(0, 2), 0.25f + 3.f / 4);
  EXPECT_FLOAT_EQ(loc2(0, 3), 0.75f + 1.f / 2);
  // 4-d: ref_xy + offset / P · ref_wh · 0.5, here with P = 2 points on one level.
  RowMatrix off4(1, 4), ref4(1, 4);
  off4 << 2.f, -1.f, 0.5f, 4.f;
  ref4 << 0.5f, 0.4f, 0.2f, 0.1f;
  const RowMatrix loc4 = msdeform_locations_reference(off4, ref4, 4, {{4, 8}}, 1, 2);
  EXPECT_FLOAT_EQ(loc4(0, 0), 0.5f + 2.f / 2 * 0.2f * 0.5f);
  EXPECT_FLOAT_EQ(loc4(0, 1), 0.4f - 1.f / 2 * 0.1f * 0.5f);
  EXPECT_FLOAT_EQ(loc4(0, 2), 0.5f + 0.5f / 2 * 0.2f * 0.5f);
  EXPECT_FLOAT_EQ(loc4(0, 3), 0.4f + 4.f / 2 * 0.1f * 0.5f);
}

TEST(MsDeformAttnReference, SoftmaxOverEachHeadsSamples) {
  const RowMatrix logits = testing::random_matrix(3, 2 * 16, -4, 4);
  const RowMatrix p = msdeform_softmax_reference(logits, 16);
  for (int q = 0; q < 3; ++q)
    for (int m = 0; m < 2; ++m) {
      EXPECT_NEAR(p.block(q, m * 16, 1, 16).sum(), 1.0, 1e-6);
      // ratios follow exp of logit differences
      EXPECT_NEAR(p(q, m * 16 + 1) / p(q, m * 16), std::exp(logits(q, m * 16 + 1) - logits(q, m * 16)), 1e-4);
    }
}

}  // namespace
}  // namespace scalehp
