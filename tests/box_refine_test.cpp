// box_refine: hand-computed values of the reference and the Vulkan shader
// against it.
#include "box_refine.h"

#include <gtest/gtest.h>

#include <cmath>

#include "error.h"
#include "op_harness.h"
#include "ops_random.h"

namespace scalehp {
namespace {

TEST(BoxRefineReference, HandValues) {
  RowMatrix ref(2, 4), delta(2, 2);
  ref << 0.5f, 0.25f, 0.3f, 0.4f, 0.f, 1.f, 0.1f, 0.2f;
  delta << 0.f, 1.f, 2.f, -1.f;
  const RowMatrix out = box_refine_reference(delta, ref);
  EXPECT_NEAR(out(0, 0), 0.5f, 1e-7);                                              // logit 0 + 0
  EXPECT_NEAR(out(0, 1), 1 / (1 + std::exp(-(1 + std::log(0.25 / 0.75)))), 1e-6);  // logit(0.25) + 1
  EXPECT_EQ(out(0, 2), 0.3f);                                                      // w, h kept
  EXPECT_EQ(out(0, 3), 0.4f);
  // ref 0 and 1 clamp to eps = 1e-3: logit ±log(1e-3 / 1) = ∓6.9078.
  EXPECT_NEAR(out(1, 0), 1 / (1 + std::exp(-(2 + std::log(1e-3)))), 1e-6);
  EXPECT_NEAR(out(1, 1), 1 / (1 + std::exp(-(-1 - std::log(1e-3)))), 1e-6);
  EXPECT_THROW(box_refine_reference(RowMatrix::Zero(2, 5), ref), InputError);
}

// Bound 1e-5: elementwise log, exp and a division; the device's log/exp may
// differ from libm by a few ulp.
TEST(BoxRefine, MatchesReference) {
  using test::Case;
  for (const Case& c : std::vector<Case>{{{{1, 4}, {1, 4}}},
                                         {{{900, 4}, {900, 4}}},
                                         {{{43, 2}, {43, 4}}},
                                         {{{21, 3}, {21, 4}}},
                                         {{{7, 1}, {7, 4}}, {{"eps", "1e-5"}}}})
    EXPECT_TRUE(test::parity("box_refine", c, 1e-5, testing::test_seed()));
  EXPECT_THROW(test::parity("box_refine", Case{{{7, 4}, {8, 4}}}, 1e-5), InputError);
}

}  // namespace
}  // namespace scalehp
