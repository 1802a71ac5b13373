// msdeform_attn: a hand-computed case for the core, the location formulas of
// the module, and (below) the Vulkan shaders against the Eigen reference.
#include "msdeform_attn.h"

#include <gtest/gtest.h>

#include <cstring>
#include <string>

#include "backend_cpu.h"
#include "backend_vulkan.h"
#include "error.h"
#include "op_harness.h"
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
    // clang-format off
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
    // clang-format on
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
      // Ratios follow exp of logit differences. The ratio reaches e^8 for
      // logits in [-4, 4], so the bound is relative: a few float ulps (1e-5).
      const double want = std::exp(logits(q, m * 16 + 1) - logits(q, m * 16));
      EXPECT_NEAR(p(q, m * 16 + 1) / p(q, m * 16), want, 1e-5 * want);
    }
}

// ---- Vulkan vs the Eigen reference ----

using test::Case;

// Bound 1e-4: each output is a weighted sum of 4·L·P bilinear taps (a
// reduction); the shader may contract y·H − 0.5 and the location formulas
// into fused multiply-adds, which moves a tap weight by ~1 ulp of the pixel
// coordinate. Measured errors are below 1e-6.
constexpr double kBound = 1e-4;

HostTensor tensor(Shape s, const RowMatrix& m) {
  HostTensor t(std::move(s));
  std::memcpy(t.f32(), m.data(), size_t(m.size()) * 4);
  return t;
}

TEST(MsDeformAttn, HandComputedCaseOnBothBackends) {
  HandCase c;
  HostTensor shapes({2, 2}, DType::I32);
  const int32_t hw[4] = {2, 3, 1, 1};
  std::memcpy(shapes.i32(), hw, sizeof hw);
  // The Vulkan kernel reads D/4 vec4 texels: widen value to D = 4 with
  // columns (v, 10v, 100v, −v) for v = t+1.
  RowMatrix value(7, 4);
  value << c.value, 10 * c.value.col(1), -c.value.col(0);
  const std::vector<HostTensor> in = {tensor({7, 1, 4}, value), shapes, tensor({1, 1, 2, 4, 2}, c.loc),
                                      tensor({1, 1, 2, 4}, c.weights)};
  for (const HostTensor& out :
       {test::reference("msdeform_attn", in, {})[0], test::on_vulkan("msdeform_attn", in, {})[0]}) {
    ASSERT_EQ(out.shape, (Shape{1, 4}));
    EXPECT_NEAR(out.f32()[0], 7.05f, 1e-5);
    EXPECT_NEAR(out.f32()[1], 70.5f, 1e-4);
    EXPECT_NEAR(out.f32()[2], 705.f, 1e-3);
    EXPECT_NEAR(out.f32()[3], -7.05f, 1e-5);
  }
}

TEST(MsDeformAttn, MatchesReference) {
  // (Lq, M, D, L, P, S): single pixel levels, odd splits, ScaleHP's decoder shape.
  struct Dims {
    int64_t Lq, M, D, L, P, S;
  };
  for (const Dims& d : {Dims{1, 1, 4, 1, 1, 1}, Dims{7, 2, 8, 3, 3, 43}, Dims{43, 8, 32, 4, 4, 1000},
                        Dims{300, 8, 32, 4, 4, 1343}, Dims{13, 3, 12, 2, 5, 7}}) {
    const Case c{{{d.S, d.M, d.D}, {d.L, 2}, {d.Lq, d.M, d.L, d.P, 2}, {d.Lq, d.M, d.L, d.P}}, {}};
    EXPECT_TRUE(test::parity("msdeform_attn", c, kBound, testing::test_seed()));
  }
}

// The level shapes the op tests and `bench ops` draw: an image's levels where
// S is an image's token count (ScaleHP's 1280×960 and 256×192 inputs), else a
// split into awkward sizes that still sums to S.
TEST(MsDeformSample, RandomLevelsAreAnImagesWhereThereIsOne) {
  const OpDef& d = get_op("msdeform_sample");
  auto levels = [&](int64_t S, int64_t L) {
    const Case c{{{S, 8}, {L, 2}, {1, 4 * L}, {1, 2 * L}, {1, 1, 4}}, {{"heads", "2"}, {"points", "1"}}};
    const HostTensor shapes = test::random_inputs(d, c, testing::rng())[1];
    return std::vector<int32_t>(shapes.i32(), shapes.i32() + 2 * L);
  };
  EXPECT_EQ(levels(19200 + 4800 + 1200 + 300, 4), (std::vector<int32_t>{120, 160, 60, 80, 30, 40, 15, 20}));
  EXPECT_EQ(levels(768 + 192 + 48 + 12, 4), (std::vector<int32_t>{24, 32, 12, 16, 6, 8, 3, 4}));
  EXPECT_EQ(levels(8 * 11 + 4 * 6 + 2 * 3, 3),
            (std::vector<int32_t>{8, 11, 4, 6, 2, 3}));  // odd sides round up
  for (const auto& [S, L] : {std::pair<int64_t, int64_t>{7, 2}, {43, 3}, {12751, 1}}) {
    const std::vector<int32_t> hw = levels(S, L);
    int64_t sum = 0;
    for (int64_t l = 0; l < L; ++l) {
      EXPECT_GE(hw[2 * l], 1);
      EXPECT_GE(hw[2 * l + 1], 1);
      sum += int64_t(hw[2 * l]) * hw[2 * l + 1];
    }
    EXPECT_EQ(sum, S) << "S " << S << ", L " << L;
  }
}

TEST(MsDeformSample, MatchesReference) {
  // (Lq, M, D, L, P, S, R, ref_dim)
  struct Dims {
    int64_t Lq, M, D, L, P, S, R, r;
  };
  for (const Dims& d :
       {Dims{1, 1, 4, 1, 1, 1, 1, 2}, Dims{43, 8, 32, 4, 4, 1000, 4, 2}, Dims{300, 8, 32, 4, 4, 1343, 1, 4},
        Dims{7, 2, 8, 3, 3, 43, 3, 4}, Dims{172, 8, 32, 4, 4, 500, 1, 4},
        Dims{343, 8, 32, 4, 4, 343, 4, 2}}) {  // encoder: one query per token
    const Case c{
        {{d.S, d.M * d.D}, {d.L, 2}, {d.Lq, d.M * d.L * d.P * 2}, {d.Lq, d.M * d.L * d.P}, {d.Lq, d.R, d.r}},
        {{"heads", std::to_string(d.M)}, {"points", std::to_string(d.P)}}};
    EXPECT_TRUE(test::parity("msdeform_sample", c, kBound, testing::test_seed()));
    Case packed = c;  // the logits inside the offsets
    packed.inputs[2] = {d.Lq, d.M * d.L * d.P * 3}, packed.inputs[3] = {};
    EXPECT_TRUE(test::parity("msdeform_sample", packed, kBound, testing::test_seed()));
  }
}

// The reference's three steps on an op's inputs 1-4 (shapes, offsets,
// logits or none, reference): level shapes, locations, softmaxed weights.
struct ComposedSteps {
  std::vector<LevelShape> levels;
  RowMatrix loc, weights;
};

ComposedSteps composed_steps(const std::vector<HostTensor>& in, int64_t M, int64_t P) {
  ComposedSteps c;
  const int64_t L = in[1].dim(0), Lq = in[4].dim(0), R = in[4].dim(1), r = in[4].dim(2), n = M * L * P;
  for (int64_t l = 0; l < L; ++l) c.levels.push_back({in[1].i32()[2 * l], in[1].i32()[2 * l + 1]});
  const bool packed = in[3].shape.empty();
  const auto rows = Eigen::Map<const RowMatrix>(in[2].f32(), Lq, n * (packed ? 3 : 2));
  RowMatrix ref(Lq, L * r);
  for (int64_t q = 0; q < Lq; ++q)
    for (int64_t l = 0; l < L; ++l)
      for (int64_t k = 0; k < r; ++k) ref(q, l * r + k) = in[4].f32()[(q * R + (R == 1 ? 0 : l)) * r + k];
  c.loc = msdeform_locations_reference(rows.leftCols(2 * n), ref, int(r), c.levels, int(M), int(P));
  const RowMatrix logits =
      packed ? RowMatrix(rows.rightCols(n)) : RowMatrix(Eigen::Map<const RowMatrix>(in[3].f32(), Lq, n));
  c.weights = msdeform_softmax_reference(logits, int(L * P));
  return c;
}

void expect_bit_equal(const HostTensor& got, const RowMatrix& want) {
  ASSERT_EQ(got.numel(), want.size());
  for (int64_t i = 0; i < got.numel(); ++i) ASSERT_EQ(got.f32()[i], want.data()[i]) << "element " << i;
}

// The CPU ops fuse the softmax, the locations and the sampling per query;
// they must equal the references composed of those steps to the bit, for
// every head size (8, 16, 32 and 64 have loops of their own), both reference
// kinds, per-level references and logits inside the offsets.
TEST(MsDeformSample, CpuPathIsTheComposedReferenceBitForBit) {
  struct Dims {
    int64_t Lq, M, D, L, P, S, R, r;
  };
  std::mt19937 rng(testing::test_seed());
  for (const Dims& d :
       {Dims{1, 1, 4, 1, 1, 1, 1, 2}, Dims{43, 8, 32, 4, 4, 1000, 4, 2}, Dims{30, 4, 16, 4, 4, 1112, 1, 4},
        Dims{7, 2, 8, 3, 3, 43, 3, 4}, Dims{5, 3, 64, 2, 5, 77, 2, 2}, Dims{9, 2, 12, 4, 2, 300, 1, 4}}) {
    for (bool packed : {false, true}) {
      const int64_t n = d.M * d.L * d.P;
      const Case c{{{d.S, d.M * d.D},
                    {d.L, 2},
                    {d.Lq, n * (packed ? 3 : 2)},
                    packed ? Shape{} : Shape{d.Lq, n},
                    {d.Lq, d.R, d.r}},
                   {{"heads", std::to_string(d.M)}, {"points", std::to_string(d.P)}}};
      SCOPED_TRACE(test::describe("msdeform_sample", c));
      const std::vector<HostTensor> in = test::random_inputs(get_op("msdeform_sample"), c, rng);
      const ComposedSteps steps = composed_steps(in, d.M, d.P);
      expect_bit_equal(test::reference("msdeform_sample", in, c.attrs)[0],
                       msdeform_attn_reference(Eigen::Map<const RowMatrix>(in[0].f32(), d.S, d.M * d.D),
                                               steps.levels, int(d.M), int(d.P), steps.loc, steps.weights));
    }
  }
}

// msdeform_sample_proj shapes: (Lq, M, D, L, P, S, R, ref_dim, C).
struct ProjDims {
  int64_t Lq, M, D, L, P, S, R, r, C;
};

Case proj_case(const ProjDims& d) {
  return {{{d.S, d.C},
           {d.L, 2},
           {d.Lq, d.M * d.L * d.P * 2},
           {d.Lq, d.M * d.L * d.P},
           {d.Lq, d.R, d.r},
           {d.M * d.D, d.C},
           {d.M * d.D}},
          {{"heads", std::to_string(d.M)}, {"points", std::to_string(d.P)}},
          {"weight", "bias"}};
}

// Single pixel levels; C/4 texels below, at and above the 64 lanes of a
// workgroup; D not a multiple of 4 and C != M·D; L·P = 64; the bundled
// model's hand decoder (C = 64, 4 heads) and ScaleHP's (C = 256, 8 heads).
const ProjDims kProjShapes[] = {
    {1, 1, 4, 1, 1, 1, 1, 2, 4},       {7, 2, 8, 3, 3, 43, 3, 4, 16},     {3, 3, 5, 2, 5, 77, 2, 2, 12},
    {2, 2, 8, 4, 16, 300, 1, 4, 16},   {42, 4, 16, 4, 4, 1020, 1, 4, 64}, {172, 8, 32, 4, 4, 500, 1, 4, 256},
    {9, 8, 64, 4, 4, 2000, 1, 4, 512}, {30, 4, 16, 4, 4, 1020, 4, 2, 64},
};

TEST(MsDeformSampleProj, MatchesReference) {
  for (const ProjDims& d : kProjShapes) {
    EXPECT_TRUE(test::parity("msdeform_sample_proj", proj_case(d), kBound, testing::test_seed()));
    Case packed = proj_case(d);  // the logits inside the offsets
    packed.inputs[2] = {d.Lq, d.M * d.L * d.P * 3}, packed.inputs[3] = {};
    EXPECT_TRUE(test::parity("msdeform_sample_proj", packed, kBound, testing::test_seed()));
  }
}

// Logits given inside the offsets ([Lq, M·L·P·3], each row's offsets then its
// logits, as the module's one stacked linear writes them) give exactly the
// result of separate tensors, on both backends and for both sampling ops.
TEST(MsDeformSampleProj, LogitsInsideTheOffsetsAreReadInPlace) {
  std::mt19937 rng(testing::test_seed());
  for (const ProjDims& d : {kProjShapes[1], kProjShapes[4], kProjShapes[7]}) {
    const Case c = proj_case(d);
    SCOPED_TRACE(test::describe("msdeform_sample_proj", c));
    std::vector<HostTensor> in = test::random_inputs(get_op("msdeform_sample_proj"), c, rng);
    const int64_t n = d.M * d.L * d.P;
    HostTensor both({d.Lq, 3 * n});
    for (int64_t q = 0; q < d.Lq; ++q) {
      std::memcpy(both.f32() + q * 3 * n, in[2].f32() + q * 2 * n, size_t(2 * n) * 4);
      std::memcpy(both.f32() + q * 3 * n + 2 * n, in[3].f32() + q * n, size_t(n) * 4);
    }
    std::vector<HostTensor> packed = in;
    packed[2] = both, packed[3] = HostTensor();
    // msdeform_sample on the projected value (here: the input itself, C = M·D).
    const std::vector<HostTensor> value_in = {in[0], in[1], in[2], in[3], in[4]};
    const std::vector<HostTensor> value_packed = {in[0], in[1], both, HostTensor(), in[4]};
    for (auto run : {&test::reference, &test::on_vulkan}) {
      EXPECT_EQ(test::max_rel_error(run("msdeform_sample_proj", packed, c.attrs)[0],
                                    run("msdeform_sample_proj", in, c.attrs)[0]),
                0.0);
      if (d.C == d.M * d.D) {
        EXPECT_EQ(test::max_rel_error(run("msdeform_sample", value_packed, c.attrs)[0],
                                      run("msdeform_sample", value_in, c.attrs)[0]),
                  0.0);
      }
    }
  }
}

TEST(MsDeformSampleProj, CpuPathIsTheComposedReferenceBitForBit) {
  std::mt19937 rng(testing::test_seed());
  for (const ProjDims& d : kProjShapes)
    for (bool packed : {false, true}) {
      Case c = proj_case(d);
      if (packed) c.inputs[2] = {d.Lq, d.M * d.L * d.P * 3}, c.inputs[3] = {};
      SCOPED_TRACE(test::describe("msdeform_sample_proj", c));
      const std::vector<HostTensor> in = test::random_inputs(get_op("msdeform_sample_proj"), c, rng);
      const ComposedSteps steps = composed_steps(in, d.M, d.P);
      const int64_t N = d.M * d.D;
      expect_bit_equal(
          test::reference("msdeform_sample_proj", in, c.attrs)[0],
          msdeform_sample_proj_reference(Eigen::Map<const RowMatrix>(in[0].f32(), d.S, d.C), steps.levels,
                                         int(d.M), int(d.P), steps.loc, steps.weights,
                                         Eigen::Map<const RowMatrix>(in[5].f32(), N, d.C),
                                         Eigen::Map<const Eigen::VectorXf>(in[6].f32(), N)));
    }
}

// The op's premise: sampling the input and projecting after equals projecting
// first (linear, then msdeform_sample), bias included, on both backends.
// Level shapes as small as 1×2 and offsets of ±3 px put many samples and
// corners outside their maps, where the bias must not be added.
TEST(MsDeformSampleProj, EqualsProjectingTheValueFirst) {
  std::mt19937 rng(testing::test_seed());
  for (const ProjDims& d : kProjShapes) {
    const Case c = proj_case(d);
    SCOPED_TRACE(test::describe("msdeform_sample_proj", c));
    const std::vector<HostTensor> in = test::random_inputs(get_op("msdeform_sample_proj"), c, rng);
    const auto x = Eigen::Map<const RowMatrix>(in[0].f32(), d.S, d.C);
    const auto w = Eigen::Map<const RowMatrix>(in[5].f32(), d.M * d.D, d.C);
    const auto b = Eigen::Map<const Eigen::RowVectorXf>(in[6].f32(), d.M * d.D);
    RowMatrix value = x * w.transpose();
    value.rowwise() += b;
    const HostTensor want = test::reference(
        "msdeform_sample", {tensor({d.S, d.M * d.D}, value), in[1], in[2], in[3], in[4]}, c.attrs)[0];
    // CPU: the same sums in another order, 1e-5; Vulkan: the op's bound.
    EXPECT_LT(test::max_rel_error(test::reference("msdeform_sample_proj", in, c.attrs)[0], want), 1e-5);
    EXPECT_LT(test::max_rel_error(test::on_vulkan("msdeform_sample_proj", in, c.attrs)[0], want), kBound);
  }
}

TEST(MsDeformSampleProj, ChosenForFewQueriesOnALargeMemory) {
  // The bundled model (d = 64, 4 heads, 16 samples, 1020 tokens at 256 px):
  // the hand decoder's 21 joints of a hand and the detector's 30 queries
  // sample first, the encoder (a query per token) projects first.
  EXPECT_TRUE(msdeform_projects_after(21, 4, 1020, 64, 16));
  EXPECT_TRUE(msdeform_projects_after(30, 4, 1020, 64, 16));
  EXPECT_FALSE(msdeform_projects_after(1020, 4, 1020, 64, 16));
  // ScaleHP at 1280 px (d = 256, 8 heads, 25500 tokens): the hand decoder's 43
  // tokens of a hand sample first; the detector's 900 queries project first.
  EXPECT_TRUE(msdeform_projects_after(43, 8, 25500, 256, 16));
  EXPECT_FALSE(msdeform_projects_after(900, 8, 25500, 256, 16));
  // What the Vulkan kernel cannot hold.
  EXPECT_FALSE(msdeform_projects_after(1, 4, 100000, 66, 16));   // C not a multiple of 4
  EXPECT_FALSE(msdeform_projects_after(1, 4, 100000, 64, 600));  // corners past 16 KiB
}

TEST(MsDeformSampleProj, BadShapesAreInputErrors) {
  ProjDims d{7, 2, 8, 3, 3, 43, 3, 4, 16};
  Case c = proj_case(d);
  c.inputs[5] = {16, 12};  // weight columns are not C
  EXPECT_THROW(test::parity("msdeform_sample_proj", c, kBound), InputError);
  c = proj_case(d);
  c.inputs[6] = {15};  // bias is not [M*D]
  EXPECT_THROW(test::parity("msdeform_sample_proj", c, kBound), InputError);
  c = proj_case(d);
  c.inputs[5] = {15, 16}, c.inputs[6] = {15};  // M*D not a multiple of heads=2
  EXPECT_THROW(test::parity("msdeform_sample_proj", c, kBound), InputError);
  // C = 6 is fine for the CPU reference, not for the Vulkan kernel's vec4 texels.
  d.C = 6;
  std::mt19937 rng(1);
  const std::vector<HostTensor> in = test::random_inputs(get_op("msdeform_sample_proj"), proj_case(d), rng);
  EXPECT_NO_THROW(test::reference("msdeform_sample_proj", in, proj_case(d).attrs));
  EXPECT_THROW(test::on_vulkan("msdeform_sample_proj", in, proj_case(d).attrs), InputError);
}

TEST(MsDeformAttn, BadShapesAreInputErrors) {
  EXPECT_THROW(
      test::parity("msdeform_attn", Case{{{10, 2, 4}, {2, 2}, {3, 2, 3, 4, 2}, {3, 2, 3, 4}}}, kBound),
      InputError);
  EXPECT_THROW(
      test::parity("msdeform_attn", Case{{{10, 2, 4}, {2, 2}, {3, 2, 2, 4, 2}, {3, 2, 2, 5}}}, kBound),
      InputError);
  // Level shapes that do not cover S: the CPU reference refuses them.
  HandCase c;
  HostTensor shapes({2, 2}, DType::I32);
  const int32_t hw[4] = {2, 3, 2, 2};
  std::memcpy(shapes.i32(), hw, sizeof hw);
  EXPECT_THROW(test::reference("msdeform_attn",
                               {tensor({7, 1, 2}, c.value), shapes, tensor({1, 1, 2, 4, 2}, c.loc),
                                tensor({1, 1, 2, 4}, c.weights)},
                               {}),
               InputError);
}

// The whole module built as graph nodes (linears + msdeform_sample) on both
// backends against msdeform_module_reference, 2-d and 4-d references.
TEST(MsDeformModule, GraphMatchesReference) {
  const int d = 64, M = 4, P = 3;
  const std::vector<LevelShape> levels{{5, 7}, {3, 4}, {1, 2}};
  const int L = int(levels.size()), S = 35 + 12 + 2;
  // 19 queries project the value first; 3 (3·4·2 < 49 tokens) sample the input.
  for (const auto& [Lq, ref_dim] : {std::pair{19, 2}, std::pair{19, 4}, std::pair{3, 2}, std::pair{3, 4}}) {
    SCOPED_TRACE("Lq " + std::to_string(Lq) + ", ref_dim " + std::to_string(ref_dim));
    MsDeformWeights w;
    w.value_proj_w = testing::random_matrix(d, d, -0.2f, 0.2f);
    w.sampling_offsets_w = testing::random_matrix(M * L * P * 2, d, -0.2f, 0.2f);
    w.attention_weights_w = testing::random_matrix(M * L * P, d, -0.5f, 0.5f);
    w.output_proj_w = testing::random_matrix(d, d, -0.2f, 0.2f);
    w.value_proj_b = testing::random_vector(d);
    w.sampling_offsets_b = testing::random_vector(M * L * P * 2, -2.f, 2.f);
    w.attention_weights_b = testing::random_vector(M * L * P);
    w.output_proj_b = testing::random_vector(d);
    const RowMatrix query = testing::random_matrix(Lq, d), input = testing::random_matrix(S, d);
    const RowMatrix ref1 = testing::random_matrix(Lq, ref_dim, 0.1f, 0.9f);
    RowMatrix ref_all(Lq, L * ref_dim);
    for (int l = 0; l < L; ++l) ref_all.middleCols(l * ref_dim, ref_dim) = ref1;
    const RowMatrix want = msdeform_module_reference(query, ref_all, ref_dim, input, levels, M, P, w);

    Graph g;
    const std::string pre = "transformer.encoder.layers.0.self_attn";
    auto weight = [&](const std::string& n, const RowMatrix& m) {
      g.weight(pre + "." + n, tensor({m.rows(), m.cols()}, m));
    };
    auto bias = [&](const std::string& n, const Vector& v) {
      g.weight(pre + "." + n, tensor({v.size()}, v.transpose()));
    };
    weight("value_proj.weight", w.value_proj_w);
    bias("value_proj.bias", w.value_proj_b);
    weight("sampling_offsets.weight", w.sampling_offsets_w);
    bias("sampling_offsets.bias", w.sampling_offsets_b);
    weight("attention_weights.weight", w.attention_weights_w);
    bias("attention_weights.bias", w.attention_weights_b);
    weight("output_proj.weight", w.output_proj_w);
    bias("output_proj.bias", w.output_proj_b);
    const TensorId q = g.input("query", {Lq, d}), r = g.input("reference", {Lq, 1, ref_dim});
    const TensorId x = g.input("input", {S, d}), s = g.input("shapes", {L, 2}, DType::I32);
    g.keep(add_msdeform_module(g, q, r, x, s, pre, M, P));
    EXPECT_EQ(g.has(pre + ".value"), Lq == 19);  // value_proj's node, where the value is projected first
    HostTensor shapes({L, 2}, DType::I32);
    for (int l = 0; l < L; ++l) shapes.i32()[2 * l] = levels[l].H, shapes.i32()[2 * l + 1] = levels[l].W;
    CpuBackend cpu(g);
    VulkanBackend vk(test::context(), g);
    for (Backend* b : {static_cast<Backend*>(&cpu), static_cast<Backend*>(&vk)}) {
      b->set_input("query", tensor({Lq, d}, query));
      b->set_input("reference", tensor({Lq, 1, ref_dim}, ref1));
      b->set_input("input", tensor({S, d}, input));
      b->set_input("shapes", shapes);
    }
    vk.poison();
    cpu.run();
    vk.run();
    const HostTensor c = cpu.read(pre + ".out"), v = vk.read(pre + ".out");
    // CPU graph = reference composition, up to GEMM summation order: 1e-5.
    EXPECT_LT(testing::max_rel_error(Eigen::Map<const RowMatrix>(c.f32(), Lq, d), want), 1e-5);
    // Vulkan: four GEMMs and the sampling, reductions: 1e-4.
    EXPECT_LT(testing::max_rel_error(Eigen::Map<const RowMatrix>(v.f32(), Lq, d), want), kBound);
  }
}

// Level shapes that do not cover S are refused by both backends (the test below); the
// shaders, which read them from the device, must still never read outside the value. A level of -2 rows moved
// every later level's start back by 2·W (a negative texel index for the first level), and one of 65536×65536
// wrapped its H·W to 0 and was sampled as a level 65536 pixels wide. Now the first level that does not fit,
// and every level after it, adds nothing: the result is the CPU's on valid shapes with those levels' samples
// moved outside the map.
TEST(MsDeformAttn, LevelShapesThatDoNotFitAddNothingOnVulkan) {
  const int64_t Lq = 5, M = 2, D = 8, L = 3, P = 2, C = M * D;
  const int32_t good[6] = {4, 5, 2, 3, 1, 2};  // S = 20 + 6 + 2
  const int64_t S = 28;
  struct Bad {
    int32_t hw[6];
    int first_out;  // the first level that adds nothing
  };
  const Bad bad[] = {{{-1, 6, 4, 5, 2, 3}, 0},
                     {{4, 5, -2, 3, 1, 2}, 1},
                     {{4, 5, 65536, 65536, 1, 2}, 1},
                     {{4, 5, 2, 3, 3, 3}, 2}};  // ends past S: skipped before too
  std::mt19937 rng(testing::test_seed());
  const Attrs attrs{{"heads", std::to_string(M)}, {"points", std::to_string(P)}};
  // (op, its inputs from a valid case, index of loc/offsets, the value that moves a sample out)
  struct OpCase {
    const char* op;
    Case c;
    float outside;
  };
  const OpCase ops[] = {
      {"msdeform_attn", {{{S, M, D}, {L, 2}, {Lq, M, L, P, 2}, {Lq, M, L, P}}, {}}, 5.f},
      {"msdeform_sample", {{{S, C}, {L, 2}, {Lq, M * L * P * 2}, {Lq, M * L * P}, {Lq, L, 2}}, attrs}, 1e6f},
      {"msdeform_sample", {{{S, C}, {L, 2}, {Lq, M * L * P * 2}, {Lq, M * L * P}, {Lq, 1, 4}}, attrs}, 1e7f},
      {"msdeform_sample_proj",
       {{{S, C}, {L, 2}, {Lq, M * L * P * 2}, {Lq, M * L * P}, {Lq, L, 2}, {C, C}, {C}},
        attrs,
        {"weight", "bias"}},
       1e6f},
  };
  for (const OpCase& o : ops) {
    SCOPED_TRACE(test::describe(o.op, o.c));
    std::vector<HostTensor> in = test::random_inputs(get_op(o.op), o.c, rng);
    std::memcpy(in[1].i32(), good, sizeof good);
    for (const Bad& b : bad) {
      SCOPED_TRACE("shapes " + std::to_string(b.hw[0]) + "," + std::to_string(b.hw[1]) + " " +
                   std::to_string(b.hw[2]) + "," + std::to_string(b.hw[3]) + " " + std::to_string(b.hw[4]) +
                   "," + std::to_string(b.hw[5]));
      std::vector<HostTensor> moved = in;  // valid shapes, the levels from first_out on sampled outside
      float* loc = moved[2].f32();
      for (int64_t q = 0; q < Lq; ++q)
        for (int64_t m = 0; m < M; ++m)
          for (int64_t l = b.first_out; l < L; ++l)
            for (int64_t p = 0; p < P; ++p)
              for (int a = 0; a < 2; ++a) loc[(((q * M + m) * L + l) * P + p) * 2 + a] = o.outside;
      const HostTensor want = test::reference(o.op, moved, o.c.attrs)[0];
      std::vector<HostTensor> given = in;
      std::memcpy(given[1].i32(), b.hw, sizeof b.hw);
      EXPECT_THROW(test::reference(o.op, given, o.c.attrs), InputError);
      const HostTensor got = test::on_vulkan_unchecked(o.op, given, o.c.attrs)[0];
      EXPECT_LE(test::max_rel_error(got, want), kBound);
    }
  }
}

// Level shapes that do not cover value's S tokens, or a level that is not positive, are
// refused by both backends in the reference's words as the input is set (the Vulkan kernels
// sampled past value or returned zeros, exit 0 from `scalehp op`), and as the node is added
// where the shapes are a weight, as in the model.
TEST(MsDeformAttn, LevelShapesThatDoNotFitValueAreRefusedOnBothBackends) {
  const Attrs sample_attrs{{"heads", "2"}, {"points", "3"}};
  const std::vector<std::pair<std::string, Case>> cases = {
      {"msdeform_attn", Case{{{43, 2, 4}, {3, 2}, {7, 2, 3, 3, 2}, {7, 2, 3, 3}}}},
      {"msdeform_sample", Case{{{43, 8}, {3, 2}, {7, 36}, {7, 18}, {7, 3, 4}}, sample_attrs}},
      {"msdeform_sample_proj", proj_case({7, 2, 8, 3, 3, 43, 3, 4, 16})}};
  const std::vector<std::pair<std::vector<int32_t>, std::string>> bad = {
      {{5, 8, 1, 1, 1, 1}, "msdeform_attn: the level shapes cover 42 tokens but value has S=43"},
      {{40, 50, 1, 1, 1, 1}, "msdeform_attn: the level shapes cover 2002 tokens but value has S=43"},
      {{0, 20, 5, 4, 3, 1}, "msdeform_attn: every level shape must be positive"},
      {{-5, -8, 1, 1, 1, 1}, "msdeform_attn: every level shape must be positive"}};
  using test::refused_with;
  for (const auto& [op, c] : cases) {
    std::mt19937 rng(7);
    std::vector<HostTensor> in = test::random_inputs(get_op(op), c, rng);
    for (const auto& [hw, want] : bad) {
      std::memcpy(in[1].i32(), hw.data(), hw.size() * sizeof(int32_t));
      EXPECT_TRUE(refused_with([&, &op = op, &c = c] { test::on_vulkan(op, in, c.attrs); }, want)) << op;
      EXPECT_TRUE(refused_with([&, &op = op, &c = c] { test::reference(op, in, c.attrs); }, want)) << op;
      Case as_weight = c;
      as_weight.weights.push_back("shapes");
      EXPECT_TRUE(refused_with([&, &op = op] { test::op_graph(get_op(op), as_weight, in); }, want)) << op;
    }
  }
}

}  // namespace
}  // namespace scalehp
