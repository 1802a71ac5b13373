// linear, Vulkan vs Eigen. Bound 1e-4 (max-norm relative): both sides sum K
// fp32 products in different orders (Eigen blocks and vectorizes, the shader
// runs k sequentially with fma), so rounding error grows like sqrt(K)·2^-24
// times the magnitude of the terms; at K = 2048 with inputs in [-1,1] that is
// ~1e-6 of max|y| typically, and the bound leaves a wide margin.
#include "op_harness.h"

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
