// llvmpipe ends every loop of a shader invocation once the invocation has run
// 65535 loop iterations in all (docs/ENGINE.md). The kernels whose loops grow
// with a shape refuse, on llvmpipe, the shapes past that limit with an
// InputError (check_loop_iterations), instead of returning a wrong output;
// shapes just under it still run and match the reference.
#include <gtest/gtest.h>

#include <string>
#include <vector>

#include "error.h"
#include "op_harness.h"
#include "ops_random.h"

namespace scalehp {
namespace {

using test::Case;

bool on_llvmpipe() { return test::context().info().driver.find("llvmpipe") != std::string::npos; }

// The op on Vulkan at these shapes: an InputError that names the op and llvmpipe.
void expect_refused(const std::string& op, const Case& c) {
  SCOPED_TRACE(test::describe(op, c));
  std::mt19937 rng(testing::test_seed());
  const std::vector<HostTensor> in = test::random_inputs(get_op(op), c, rng);
  try {
    test::on_vulkan(op, in, c.attrs);
    ADD_FAILURE() << "ran past llvmpipe's loop limit without an error";
  } catch (const InputError& e) {
    const std::string what = e.what();
    EXPECT_NE(what.find(op + ": at "), std::string::npos) << what;
    EXPECT_NE(what.find("llvmpipe stops every loop"), std::string::npos) << what;
  }
}

TEST(LoopLimit, ShapesPastItAreRefusedOnLlvmpipe) {
  if (!on_llvmpipe()) GTEST_SKIP() << "the limit is llvmpipe's";
  expect_refused("linear", {{{1, 70001}, {1, 70001}, {}, {}}});      // one pass per float of K
  expect_refused("linear", {{{1, 280000}, {1, 280000}, {}, {}}});    // one per texel
  expect_refused("conv2d", {{{4000, 3, 3}, {1, 4000, 3, 3}, {1}}});  // C × 3×3
  expect_refused("conv2d", {{{9, 140000}, {1, 140000, 3, 3}, {1}}, {{"H", "3"}, {"W", "3"}}});  // token-major
  expect_refused("head_fold", {{{1, 70000}, {70000, 1}, {}}, {{"heads", "1"}}});
  expect_refused("layernorm", {{{1, 600000}, {600000}, {600000}, {}}});
  expect_refused("softmax", {{{1, 800000}, {}}});
}

// Just under the limit the kernels run, and right: the guard's bounds are
// upper bounds of the loops' iterations, not far above them. Each output is a
// sum of 65000 products of uniform noise, ~85 in size, whose float32 rounding
// differs by ~1e-4 absolute between the backends; 16 outputs, so that the
// max-norm the bound is relative to is never one that cancelled to ~1 (with 2
// or 3 outputs it was, for one seed in a few dozen: 1.3e-4 relative).
TEST(LoopLimit, ShapesJustUnderItRun) {
  EXPECT_TRUE(test::parity("linear", {{{1, 65001}, {16, 65001}, {}, {}}}, 1e-4, testing::test_seed()));
  EXPECT_TRUE(test::parity("conv2d", {{{3600, 3, 3}, {2, 3600, 3, 3}, {2}}}, 1e-4, testing::test_seed()));
  EXPECT_TRUE(test::parity("head_fold", {{{1, 65000}, {65000, 16}, {}}, {{"heads", "1"}}}, 1e-4,
                           testing::test_seed()));
}

}  // namespace
}  // namespace scalehp
