// linear, Vulkan vs Eigen. Bound 1e-4 (max-norm relative): both sides sum K
// fp32 products in different orders (Eigen blocks and vectorizes, the shader
// runs k sequentially with fma), so rounding error grows like sqrt(K)·2^-24
// times the magnitude of the terms; at K = 2048 with inputs in [-1,1] that is
// ~1e-6 of max|y| typically, and the bound leaves a wide margin.
#include <random>
#include <string>
#include <utility>

#include "model_builder.h"
#include "op_harness.h"
#include "ops_random.h"

using scalehp::Shape;
using scalehp::test::Case;
using scalehp::test::parity;

TEST(Linear, MatchesReferenceOnAwkwardShapes) {
  // M, K, N: none a multiple of the 8x8 tile or the 8-lane workgroup; K = 7, 43 take the scalar path,
  // K = 4, 12, 36 the packed path with k not a multiple of 32. The packed weight is cut into panels of
  // 128 columns (8 lanes): N = 300 ends in a 44-column panel, N = 130 in a one-texel panel (2
  // columns and 2 of zero padding), N = 19 is a single narrow panel.
  const int64_t cases[][3] = {{1, 4, 1},       {7, 7, 43},   {43, 256, 7}, {300, 43, 257}, {1000, 256, 256},
                              {13, 2048, 300}, {21, 12, 19}, {45, 36, 66}, {37, 256, 130}};
  for (auto& c : cases) {
    const int64_t M = c[0], K = c[1], N = c[2];
    EXPECT_TRUE(parity("linear", Case{{{M, K}, {N, K}, {N}}, {}, {"w", "b"}}, 1e-4));
  }
}

// w as a runtime input with fewer columns than a workgroup's 8 per lane:
// narrower register tiles with more rows (1 to 7 columns per lane, up to 32
// rows), on row counts that are not multiples of any of them, at 4, 8 and 16
// lanes (ctest) so that each N meets several tile widths.
TEST(Linear, NarrowOutputsMatchReference) {
  for (int64_t N : {1, 3, 4, 9, 16, 17, 31, 33, 56, 57, 100})
    for (const auto& [M, K] : {std::pair<int64_t, int64_t>{45, 256}, {1001, 43}, {33, 12}}) {
      SCOPED_TRACE("M " + std::to_string(M) + " K " + std::to_string(K) + " N " + std::to_string(N));
      EXPECT_TRUE(parity("linear", Case{{{M, K}, {N, K}, {N}, {M, N}}}, 1e-4));
    }
  EXPECT_TRUE(parity("linear_groups", Case{{{70, 64}, {3 * 4, 64}, {3 * 4}}, {{"rows", "2,33,35"}}}, 1e-4));
}

// Every case twice: w as a graph weight (packed at load time, linear_packed.comp
// when K % 4 == 0) and w as a runtime input (linear.comp).
TEST(Linear, FusedActivationsAndResidualPackedAndUnpacked) {
  for (std::vector<std::string> weights : {std::vector<std::string>{"w", "b"}, std::vector<std::string>{}}) {
    for (const char* act : {"relu", "gelu"}) {
      EXPECT_TRUE(parity("linear", Case{{{43, 256}, {300, 256}, {300}}, {{"act", act}}, weights}, 1e-4));
      EXPECT_TRUE(parity("linear", Case{{{7, 20}, {9, 20}, {}, {7, 9}}, {{"act", act}}, weights}, 1e-4));
    }
    EXPECT_TRUE(parity("linear", Case{{{300, 2048}, {256, 2048}, {256}, {300, 256}}, {}, weights}, 1e-4));
    EXPECT_TRUE(parity("linear", Case{{{1, 8}, {3, 8}}, {}, weights}, 1e-4));  // no bias, no residual
    EXPECT_TRUE(parity("linear", Case{{{7, 43}, {1, 43}, {1}, {7, 1}}, {{"act", "gelu"}}, weights}, 1e-4));
  }
}

// The whole grid of the fused epilogue: no activation, relu and gelu, each with and
// without bias and residual, w packed (a graph weight, K % 4 == 0) and a runtime input,
// on shapes off every tile (45 rows, 36 or 1 inputs, 19 outputs).
TEST(Linear, EveryActivationBiasAndResidualCombination) {
  for (std::vector<std::string> weights : {std::vector<std::string>{"w", "b"}, std::vector<std::string>{}})
    for (const char* act : {"none", "relu", "gelu"})
      for (bool bias : {false, true})
        for (bool residual : {false, true})
          for (int64_t K : {36, 1}) {
            SCOPED_TRACE(std::string(act) + (bias ? " bias" : "") + (residual ? " residual" : "") + " K " +
                         std::to_string(K) + (weights.empty() ? " runtime w" : " graph w"));
            const Shape b = bias ? Shape{19} : Shape{}, r = residual ? Shape{45, 19} : Shape{};
            EXPECT_TRUE(parity("linear", Case{{{45, K}, {19, K}, b, r}, {{"act", act}}, weights}, 1e-4));
          }
}

TEST(Linear, ReferenceHandValues) {
  scalehp::HostTensor x({1, 2}), w({2, 2}), b({2});
  float xv[] = {1, 2}, wv[] = {1, -1, 0.5f, 0.25f}, bv[] = {0.5f, -3};
  std::copy(xv, xv + 2, x.f32());
  std::copy(wv, wv + 4, w.f32());
  std::copy(bv, bv + 2, b.f32());
  auto y = scalehp::test::reference("linear", {x, w, b}, {{"act", "relu"}})[0];
  EXPECT_FLOAT_EQ(y.f32()[0], 0.f);  // 1 - 2 + 0.5 = -0.5 -> relu 0
  EXPECT_FLOAT_EQ(y.f32()[1], 0.f);  // 0.5 + 0.5 - 3 = -2 -> 0
  y = scalehp::test::reference("linear", {x, w, b}, {})[0];
  EXPECT_FLOAT_EQ(y.f32()[0], -0.5f);
  EXPECT_FLOAT_EQ(y.f32()[1], -2.f);
}

TEST(Linear, ShapeErrorsNameTheInput) {
  try {
    parity("linear", Case{{{4, 5}, {3, 6}}}, 1e-4);
    FAIL() << "no error";
  } catch (const scalehp::InputError& e) {
    EXPECT_NE(std::string(e.what()).find("input w has shape [3,6]"), std::string::npos) << e.what();
  }
  EXPECT_THROW(parity("linear", Case{{{4, 5}, {3, 5}}, {{"act", "tanh"}}}, 1e-4), scalehp::InputError);
}

// linear_groups: groups of rows not multiples of the 8-row tile (1, 2, 42,
// 17), a group of one row, K = 43 (scalar path), four groups, activations,
// a residual and no bias; w as a graph weight and as a runtime input.
TEST(LinearGroups, MatchesReference) {
  struct G {
    const char* rows;
    int64_t M, K, N, groups;
  };
  for (std::vector<std::string> weights : {std::vector<std::string>{"w", "b"}, std::vector<std::string>{}})
    for (const G& c :
         {G{"1", 1, 4, 1, 1}, G{"2,42,42", 86, 64, 64, 3}, G{"3,5", 8, 43, 19, 2},
          G{"8,8,8,8", 32, 36, 130, 4}, G{"9,1,17", 27, 128, 192, 3}, G{"100,300", 400, 256, 200, 2}}) {
      EXPECT_TRUE(parity(
          "linear_groups",
          Case{{{c.M, c.K}, {c.groups * c.N, c.K}, {c.groups * c.N}}, {{"rows", c.rows}}, weights}, 1e-4));
      EXPECT_TRUE(parity("linear_groups",
                         Case{{{c.M, c.K}, {c.groups * c.N, c.K}, {}, {c.M, c.N}},
                              {{"rows", c.rows}, {"act", "gelu"}},
                              weights},
                         1e-4));
    }
}

// Each group equals a plain linear on its rows with its slice of w and b.
TEST(LinearGroups, EachGroupIsALinearOfItsRows) {
  std::mt19937 rng(scalehp::testing::test_seed());
  const int64_t rows[3] = {2, 42, 19}, M = 63, K = 64, N = 48;
  using scalehp::HostTensor;
  const HostTensor x = scalehp::test::random_tensor({M, K}, rng),
                   w = scalehp::test::random_tensor({3 * N, K}, rng);
  const HostTensor b = scalehp::test::random_tensor({3 * N}, rng),
                   r = scalehp::test::random_tensor({M, N}, rng);
  const scalehp::Attrs attrs{{"rows", "2,42,19"}, {"act", "relu"}};
  for (auto run : {&scalehp::test::reference, &scalehp::test::on_vulkan}) {
    const HostTensor y = run("linear_groups", {x, w, b, r}, attrs)[0];
    int64_t row0 = 0;
    for (int g = 0; g < 3; ++g) {
      const auto part = scalehp::host_rows;  // rows [r0, r0 + n)
      const HostTensor want = scalehp::test::reference(
          "linear", {part(x, row0, rows[g]), part(w, g * N, N), part(b, g * N, N), part(r, row0, rows[g])},
          {{"act", "relu"}})[0];
      EXPECT_LT(scalehp::test::max_rel_error(part(y, row0, rows[g]), want), 1e-5) << "group " << g;
      row0 += rows[g];
    }
  }
}

TEST(LinearGroups, BadRowsAreInputErrors) {
  const Shape x = {10, 8}, w = {2 * 4, 8};
  for (const char* rows : {"3,8", "a,b", "", "2,,8", "1,1,1,1,6", "0,10", "-2,12"})
    EXPECT_THROW(parity("linear_groups", Case{{x, w}, {{"rows", rows}}}, 1e-4), scalehp::InputError) << rows;
  EXPECT_THROW(parity("linear_groups", Case{{x, {9, 8}}, {{"rows", "4,6"}}}, 1e-4), scalehp::InputError);
}
