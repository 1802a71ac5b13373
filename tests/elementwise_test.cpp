// Elementwise ops, Vulkan vs Eigen. Bounds (max-norm relative error):
// add, mul, relu are exact in IEEE fp32 on both sides, so 1e-6 leaves room
// only for a different order of nothing; sigmoid, exp, gelu, inverse_sigmoid
// go through exp/log/erfc, which differ by a few ulp between libm and the
// driver (and erfc is a 1.2e-7 fit), hence 1e-5.
#include <cfloat>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "gelu.h"
#include "op_harness.h"

using scalehp::Shape;
using scalehp::test::Case;
using scalehp::test::parity;

namespace {
// {} is a 0-d tensor: one element.
const std::vector<Shape> kShapes = {{}, {1}, {7}, {43}, {300, 256}, {1000, 3}, {5, 43, 7}};
}

// inverse_sigmoid's logits are measured against a floor of 1: near x = 0.5, x / (1 - x) rounds
// by up to 6e-8 relative, so log of it is off by up to 6e-8 absolute on either backend, and a
// lone logit within 1e-2 of 0 (the 0-d and 1-element shapes) had a relative error past 1e-5
// (7.3e-5 for a logit of -1.8e-4, seed 1858210655).
TEST(Elementwise, UnaryMatchReference) {
  for (const char* op : {"sigmoid", "relu", "gelu", "exp", "inverse_sigmoid"})
    for (const Shape& s : kShapes) {
      double bound = std::string(op) == "relu" ? 1e-6 : 1e-5;
      Case c{{s}};
      if (std::string(op) == "inverse_sigmoid") c.floor = 1;
      EXPECT_TRUE(parity(op, c, bound));
    }
}

// Inputs over [-80, 80], where sigmoid and exp span 70 orders of magnitude (e^-80 is
// 1.8e-35): every element within 1e-5 of its own value, not only of the largest one. The
// driver's exp scales its argument by log2(e) in fp32, a relative error of up to ~3e-6 at
// |x| = 80.
TEST(Elementwise, SigmoidAndExpKeepEachValuesPrecisionOverAWideRange) {
  const auto wide = [](std::vector<scalehp::HostTensor>& in) {
    for (int64_t i = 0; i < in[0].numel(); ++i) in[0].f32()[i] *= 80.f;
  };
  for (const char* op : {"sigmoid", "exp"})
    for (const Shape& s : kShapes) {
      Case c{{s}, {}, {}, wide};
      c.elementwise = 1e-5;
      EXPECT_TRUE(parity(op, c, 1e-5)) << op;
    }
}

TEST(Elementwise, InverseSigmoidEpsAttribute) {
  Case c{{{43, 7}}, {{"eps", "1e-5"}}};
  c.floor = 1;  // as in UnaryMatchReference
  EXPECT_TRUE(parity("inverse_sigmoid", c, 1e-5));
}

TEST(Elementwise, BinaryMatchReferenceWithBroadcast) {
  for (const char* op : {"add", "mul"}) {
    EXPECT_TRUE(parity(op, Case{{{}, {}}}, 1e-6));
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

// The CPU GELU (kernels/gelu.h) against 0.5·x·erfc(−x/√2) in long double on
// 3.6 million floats spread over [−14, 14], where the result is a normal
// float: within 2.5 ulp (measured over every float of the range: 2.25). The
// float formula it replaced, 0.5f·x·erfcf(−x/√2f), is 200 ulp off near −13.
TEST(Gelu, WithinThreeUlpOfTheExactValue) {
  // Every 601st bit pattern of the normal floats of [-14, 14], both signs.
  std::vector<float> sample;
  uint32_t top;
  const float fourteen = 14.f;
  std::memcpy(&top, &fourteen, 4);
  for (uint32_t bits = 0x00800000u; bits <= top; bits += 601)
    for (uint32_t sign : {0u, 0x80000000u}) {
      float v;
      const uint32_t b = bits | sign;
      std::memcpy(&v, &b, 4);
      sample.push_back(v);
    }
  std::vector<float> y(sample.size());
  scalehp::gelu(sample.data(), y.data(), int64_t(sample.size()));
  double worst = 0;
  float worst_x = 0;
  for (size_t i = 0; i < sample.size(); ++i) {
    const long double v = sample[i];
    const long double want = 0.5L * v * std::erfc(-v / std::sqrt(2.0L));
    if (std::fabs(double(want)) < FLT_MIN) continue;
    const double ulp = std::ldexp(1.0, std::ilogb(double(want)) - 23);
    const double err = double(std::fabs(y[i] - want)) / ulp;
    if (err > worst) worst = err, worst_x = sample[i];
  }
  EXPECT_LE(worst, 2.5) << "at x = " << worst_x;
  // Special values: NaN stays NaN, +inf gives +inf, zero gives zero.
  const float special[3] = {std::nanf(""), INFINITY, 0.f};
  float out[3];
  scalehp::gelu(special, out, 3);
  EXPECT_TRUE(std::isnan(out[0]));
  EXPECT_EQ(out[1], INFINITY);
  EXPECT_EQ(out[2], 0.f);
}

TEST(Elementwise, BadBroadcastIsAnInputError) {
  EXPECT_THROW(parity("add", Case{{{43, 7}, {43}}}, 1e-6), scalehp::InputError);
}
