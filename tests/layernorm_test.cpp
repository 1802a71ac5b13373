// layernorm, Vulkan vs Eigen. Bound 1e-5 (max-norm relative): mean and
// variance are sums of C fp32 terms in different orders (8 interleaved lane
// partials + a subgroup tree vs Eigen's vectorized sum), a few ulp of the
// normalized output, which has magnitude ~1..4 for unit gamma.
#include "op_harness.h"

using scalehp::Shape;
using scalehp::test::Case;
using scalehp::test::parity;

TEST(Layernorm, MatchesReference) {
  for (Shape s :
       {Shape{1, 1}, Shape{1, 7}, Shape{43, 256}, Shape{300, 43}, Shape{1000, 96}, Shape{3, 7, 384}}) {
    const int64_t C = s.back();
    EXPECT_TRUE(parity("layernorm", Case{{s, {C}, {C}}, {}, {"gamma", "beta"}}, 1e-5));
  }
}

TEST(Layernorm, FusedResidualAndEps) {
  EXPECT_TRUE(parity("layernorm", Case{{{43, 256}, {256}, {256}, {43, 256}}}, 1e-5));
  EXPECT_TRUE(parity("layernorm", Case{{{7, 20}, {20}, {20}, {7, 20}}, {{"eps", "1e-3"}}}, 1e-5));
}

TEST(Layernorm, ReferenceHandValues) {
  scalehp::HostTensor x({1, 4}), g({4}), b({4});
  float xv[] = {1, 2, 3, 4};
  std::copy(xv, xv + 4, x.f32());
  g.fill(2.f);
  b.fill(1.f);
  auto y = scalehp::test::reference("layernorm", {x, g, b}, {{"eps", "0.75"}})[0];
  // mean 2.5, var 1.25, var + eps = 2: (x - 2.5) / sqrt(2) * 2 + 1
  for (int i = 0; i < 4; ++i) EXPECT_NEAR(y.f32()[i], (xv[i] - 2.5f) / std::sqrt(2.f) * 2 + 1, 1e-6);
}

TEST(Layernorm, BadShapesNameTheInput) {
  EXPECT_THROW(parity("layernorm", Case{{{4, 5}, {4}, {5}}}, 1e-5), scalehp::InputError);
  EXPECT_THROW(parity("layernorm", Case{{{4, 5}, {5}, {5}}, {{"eps", "0"}}}, 1e-5), scalehp::InputError);
}
