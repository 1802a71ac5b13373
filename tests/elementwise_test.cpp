// Elementwise ops, Vulkan vs Eigen. Bounds (max-norm relative error):
// add, mul, relu are exact in IEEE fp32 on both sides, so 1e-6 leaves room
// only for a different order of nothing; sigmoid, exp, gelu, inverse_sigmoid
// go through exp/log/erfc, which differ by a few ulp between libm and the
// driver (and erfc is a 1.2e-7 fit), hence 1e-5.
#include "op_harness.h"

using scalehp::Shape;
using scalehp::test::Case;
using scalehp::test::parity;

namespace {
const std::vector<Shape> kShapes = {{1}, {7}, {43}, {300, 256}, {1000, 3}, {5, 43, 7}};
}

TEST(Elementwise, UnaryMatchReference) {
  for (const char* op : {"sigmoid", "relu", "gelu", "exp", "inverse_sigmoid"})
    for (const Shape& s : kShapes) {
      double bound = std::string(op) == "relu" ? 1e-6 : 1e-5;
      EXPECT_TRUE(parity(op, Case{{s}}, bound));
    }
}

TEST(Elementwise, InverseSigmoidEpsAttribute) {
  EXPECT_TRUE(parity("inverse_sigmoid", Case{{{43, 7}}, {{"eps", "1e-5"}}}, 1e-5));
}

TEST(Elementwise, BinaryMatchReferenceWithBroadcast) {
  for (const char* op : {"add", "mul"}) {
    EXPECT_TRUE(parity(op, Case{{{1}, {1}}}, 1e-6));
    EXPECT_TRUE(parity(op, Case{{{43, 7}, {43, 7}}}, 1e-6));
    EXPECT_TRUE(parity(op, Case{{{300, 256}, {256}}}, 1e-6));  // bias-like broadcast
    EXPECT_TRUE(parity(op, Case{{{5, 43, 7}, {43, 7}}}, 1e-6));
  }
}

TEST(Elementwise, ReferenceHandValues) {
  using scalehp::HostTensor;
  HostTensor x({4});
  float v[] = {-2.f, 0.f, 0.5f, 3.f};
  std::copy(v, v + 4, x.f32());
  auto g = scalehp::test::reference("gelu", {x}, {})[0];
  EXPECT_NEAR(g.f32()[0], -0.0455003f, 1e-6);  // -2 * Phi(-2)
  EXPECT_NEAR(g.f32()[1], 0.f, 1e-7);
  EXPECT_NEAR(g.f32()[3], 2.9959502f, 1e-6);
  HostTensor p({3});
  float q[] = {0.f, 0.5f, 1.2f};
  std::copy(q, q + 3, p.f32());
  auto s = scalehp::test::reference("inverse_sigmoid", {p}, {})[0];
  EXPECT_NEAR(s.f32()[0], std::log(1e-3f / 1.f), 1e-6);
  EXPECT_NEAR(s.f32()[1], 0.f, 1e-7);
  EXPECT_NEAR(s.f32()[2], std::log(1.f / 1e-3f), 1e-5);  // clamped to 1 first
}

TEST(Elementwise, BadBroadcastIsAnInputError) {
  EXPECT_THROW(parity("add", Case{{{43, 7}, {43}}}, 1e-6), scalehp::InputError);
}
