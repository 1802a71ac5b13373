// Every op at the shapes `scalehp bench ops` times, ScaleHP's own up to the
// encoder of a 1280-px image (kernels/*.cpp, OpDef::bench): Vulkan against the
// CPU reference, through the parity harness. The op tests pin each op down on
// awkward shapes with its own bound; this one catches what only the real sizes
// show: a loop limit (llvmpipe's fusion attention returned garbage at 25500
// keys while its timing looked plausible), a binding or dispatch limit.
//
// Bound 1e-4 for every op, the loosest per-op bound of the op tests: at these
// sizes the largest error measured is 1.0e-5 (msdeform_sample on 25500 tokens
// in a 1280×960 image's levels; seeds 1-4 at 4, 8 and 16 lanes); a broken
// kernel is off by O(1).
#include <gtest/gtest.h>

#include <string>

#include "op.h"
#include "op_harness.h"
#include "ops_random.h"

namespace scalehp {
namespace {

TEST(BenchShapes, EveryOpMatchesTheReferenceAtScaleHPsShapes) {
  int cases = 0;
  for (const OpDef* d : all_ops())
    for (const BenchCase& b : d->bench) {
      SCOPED_TRACE(d->name + " \"" + b.label + "\"");
      EXPECT_TRUE(
          test::parity(d->name, test::Case{b.inputs, b.attrs, b.weights}, 1e-4, testing::test_seed()));
      ++cases;
    }
  EXPECT_GE(cases, 20);
}

}  // namespace
}  // namespace scalehp
