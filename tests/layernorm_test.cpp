// layernorm, Vulkan vs Eigen. Bound 1e-5 (max-norm relative): mean and
// variance are sums of C fp32 terms in different orders (8 interleaved lane
// partials + a subgroup tree vs Eigen's vectorized sum), a few ulp of the
// normalized output, which has magnitude ~1..4 for unit gamma.
#include <random>

#include "model_builder.h"
#include "op_harness.h"
#include "ops_random.h"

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

// Rows around 50 and 1000 with a spread of 1: the one-pass variance E[x²] − E[x]²
// would be off by ~1e-3 and ~20% there; the shader subtracts the mean first. With
// and without the residual (whose sum is what is normalized), scalar and vec4 rows.
// The bounds: each side's float mean is off by a few ulp of the row sum, which every
// normalized deviation carries (measured up to 1.2e-5 at 50 and 2e-4 at 1000).
TEST(Layernorm, OffsetRowsKeepTheirPrecision) {
  for (const auto& [offset, kOffsetBound] : {std::pair{50.f, 3e-5}, std::pair{1000.f, 1e-3}})
    for (Shape s : {Shape{1, 7}, Shape{43, 256}, Shape{300, 43}, Shape{9, 384}}) {
      SCOPED_TRACE("offset " + std::to_string(offset));
      const int64_t C = s.back();
      auto shift = [offset = offset](std::vector<scalehp::HostTensor>& in) {
        for (int64_t i = 0; i < in[0].numel(); ++i) in[0].f32()[i] += offset;
      };
      EXPECT_TRUE(parity("layernorm", Case{{s, {C}, {C}}, {}, {"gamma", "beta"}, shift}, kOffsetBound));
      EXPECT_TRUE(parity("layernorm", Case{{s, {C}, {C}, s}, {}, {}, shift}, kOffsetBound));
    }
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

// Row groups with their own gamma and beta ([G·C]): groups not multiples of
// the 8 rows a workgroup loops over, a group of one row, the scalar path
// (C = 43), four groups, with and without the residual; and each group equals
// a plain layernorm of its rows with its slice of gamma and beta.
TEST(Layernorm, RowGroupsTakeTheirOwnGammaAndBeta) {
  struct G {
    const char* rows;
    int64_t M, C, groups;
  };
  for (const G& c :
       {G{"2,42,42", 86, 64, 3}, G{"1", 1, 7, 1}, G{"3,5", 8, 43, 2}, G{"9,1,17,3", 30, 256, 4}}) {
    const int64_t n = c.groups * c.C;
    EXPECT_TRUE(
        parity("layernorm", Case{{{c.M, c.C}, {n}, {n}}, {{"rows", c.rows}}, {"gamma", "beta"}}, 1e-5));
    EXPECT_TRUE(parity("layernorm", Case{{{c.M, c.C}, {n}, {n}, {c.M, c.C}}, {{"rows", c.rows}}}, 1e-5));
  }
  std::mt19937 rng(scalehp::testing::test_seed());
  using scalehp::HostTensor;
  const HostTensor x = scalehp::test::random_tensor({11, 20}, rng),
                   g = scalehp::test::random_tensor({40}, rng);
  const HostTensor b = scalehp::test::random_tensor({40}, rng);
  for (auto run : {&scalehp::test::reference, &scalehp::test::on_vulkan}) {
    const HostTensor y = run("layernorm", {x, g, b, HostTensor()}, {{"rows", "4,7"}})[0];
    for (int k = 0; k < 2; ++k) {
      const int64_t r0 = k == 0 ? 0 : 4, n = k == 0 ? 4 : 7;
      const HostTensor want =
          scalehp::test::reference("layernorm",
                                   {scalehp::host_rows(x, r0, n), scalehp::host_rows(g, 20 * k, 20),
                                    scalehp::host_rows(b, 20 * k, 20)},
                                   {})[0];
      EXPECT_LT(scalehp::test::max_rel_error(scalehp::host_rows(y, r0, n), want), 1e-6) << "group " << k;
    }
  }
  // Rows that do not sum to M, or gamma not [G·C]: shape errors.
  EXPECT_THROW(parity("layernorm", Case{{{11, 20}, {40}, {40}}, {{"rows", "4,6"}}}, 1e-5),
               scalehp::InputError);
  EXPECT_THROW(parity("layernorm", Case{{{11, 20}, {20}, {20}}, {{"rows", "4,7"}}}, 1e-5),
               scalehp::InputError);
  EXPECT_THROW(parity("layernorm", Case{{{11, 20}, {40}, {40}}, {{"rows", "4,x"}}}, 1e-5),
               scalehp::InputError);
}
