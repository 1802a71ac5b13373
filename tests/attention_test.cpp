// attention: the Eigen reference against a per-element loop in double, and
// (below) the fused Vulkan shader against the reference.
#include "attention.h"

#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <limits>
#include <string>

#include "error.h"
#include "op_harness.h"
#include "ops_random.h"

namespace scalehp {
namespace {

using testing::random_matrix;

RowMatrix naive_attention(const RowMatrix& q, const RowMatrix& k, const RowMatrix& v, int heads,
                          const RowMatrix* mask) {
  const int Lq = int(q.rows()), Lk = int(k.rows()), D = int(q.cols()) / heads;
  const bool per_head = mask && mask->rows() != Lq;
  RowMatrix out(Lq, q.cols());
  for (int h = 0; h < heads; ++h)
    for (int i = 0; i < Lq; ++i) {
      std::vector<double> s(Lk);
      double m = -INFINITY;
      for (int j = 0; j < Lk; ++j) {
        double dot = 0;
        for (int d = 0; d < D; ++d) dot += double(q(i, h * D + d)) * k(j, h * D + d);
        s[j] = dot / std::sqrt(double(D)) + (mask ? (*mask)(per_head ? h * Lq + i : i, j) : 0.0);
        m = std::max(m, s[j]);
      }
      double sum = 0;
      for (int j = 0; j < Lk; ++j) sum += (s[j] = std::isinf(m) ? 0.0 : std::exp(s[j] - m));
      for (int d = 0; d < D; ++d) {
        double acc = 0;
        for (int j = 0; j < Lk; ++j) acc += s[j] * v(j, h * D + d);
        out(i, h * D + d) = float(sum > 0 ? acc / sum : 0.0);
      }
    }
  return out;
}

TEST(AttentionReference, MatchesNaiveLoop) {
  struct Case {
    int Lq, Lk, heads, D;
    int mask;
  } cases[] = {{1, 1, 1, 32, 0}, {7, 43, 8, 32, 1}, {43, 7, 2, 64, 2}, {13, 300, 4, 8, 1}, {5, 5, 3, 4, 2}};
  for (const Case& c : cases) {
    SCOPED_TRACE("Lq " + std::to_string(c.Lq) + " Lk " + std::to_string(c.Lk) + " heads " +
                 std::to_string(c.heads) + " D " + std::to_string(c.D) + " mask " + std::to_string(c.mask));
    const RowMatrix q = random_matrix(c.Lq, c.heads * c.D, -2, 2),
                    k = random_matrix(c.Lk, c.heads * c.D, -2, 2), v = random_matrix(c.Lk, c.heads * c.D);
    const RowMatrix mask = random_matrix(c.mask == 2 ? c.heads * c.Lq : c.Lq, c.Lk, -3, 0);
    const RowMatrix* m = c.mask ? &mask : nullptr;
    EXPECT_LT(testing::max_rel_error(attention_reference(q, k, v, c.heads, m),
                                     naive_attention(q, k, v, c.heads, m)),
              1e-5);
  }
}

TEST(AttentionReference, FullyMaskedRowIsZeroAndShapesAreChecked) {
  const RowMatrix q = random_matrix(3, 8), k = random_matrix(4, 8), v = random_matrix(4, 8);
  RowMatrix mask = RowMatrix::Zero(3, 4);
  mask.row(1).setConstant(-std::numeric_limits<float>::infinity());
  mask(2, 0) = -std::numeric_limits<float>::infinity();
  const RowMatrix out = attention_reference(q, k, v, 2, &mask);
  EXPECT_EQ(out.row(1).cwiseAbs().maxCoeff(), 0.f);
  EXPECT_TRUE(out.allFinite());
  EXPECT_LT(testing::max_rel_error(out, naive_attention(q, k, v, 2, &mask)), 1e-5);
  EXPECT_THROW(attention_reference(q, k, v, 3, nullptr), InputError);
  const RowMatrix bad_mask = RowMatrix::Zero(3, 5);
  EXPECT_THROW(attention_reference(q, k, v, 2, &bad_mask), InputError);
}

// ---- Vulkan vs the Eigen reference, through the parity harness ----

using test::Case;

// Bound 1e-4: every output is a softmax-weighted sum over Lk keys of D-long
// dot products, a reduction; the shader sums in another order (online
// softmax, base-2 exponent, 4 keys per rescale) than Eigen's GEMM. Measured
// errors are ~1e-6.
constexpr double kBound = 1e-4;

TEST(Attention, MatchesReference) {
  const std::vector<Case> cases = {
      {{{1, 32}, {1, 32}, {1, 32}, {}}, {{"heads", "1"}}},
      {{{7, 256}, {43, 256}, {43, 256}, {7, 43}}, {{"heads", "8"}}},
      {{{43, 128}, {7, 128}, {7, 128}, {2, 43, 7}}, {{"heads", "2"}}},  // per-head mask, D 64
      {{{300, 256}, {1000, 256}, {1000, 256}, {}}, {{"heads", "8"}}},
      {{{13, 32}, {300, 32}, {300, 32}, {13, 300}}, {{"heads", "4"}}},                        // D 8
      {{{4 * 43, 256}, {4 * 43, 256}, {4 * 43, 256}, {}}, {{"heads", "8"}, {"batch", "4"}}},  // hands
      {{{3 * 9, 96}, {3 * 5, 96}, {3 * 5, 96}, {9, 5}}, {{"heads", "3"}, {"batch", "3"}}},
  };
  for (const Case& c : cases) EXPECT_TRUE(test::parity("attention", c, kBound, testing::test_seed()));
}

// A lane computes a tile of 8 queries, or 4, 2, 1 where a head has fewer: every tile
// size, with a tail (3, 5, 9 and 17 queries), alone, in batches, split over long keys.
TEST(Attention, EveryQueryTileAndItsTailMatchReference) {
  std::vector<Case> cases;
  for (int64_t lq : {1, 2, 3, 4, 5, 8, 9, 17}) {
    cases.push_back({{{lq, 64}, {43, 64}, {43, 64}, {2, lq, 43}}, {{"heads", "2"}}});
    cases.push_back({{{3 * lq, 32}, {3 * 7, 32}, {3 * 7, 32}, {}}, {{"heads", "1"}, {"batch", "3"}}});
    cases.push_back({{{lq, 256}, {2100, 256}, {2100, 256}, {lq, 2100}}, {{"heads", "1"}}});
  }
  for (const Case& c : cases) EXPECT_TRUE(test::parity("attention", c, kBound));
}

// Long key sequences, which the kernel splits: few queries over many keys (the
// encoder's text tokens reading every image token) and heads of 192 or 256,
// whose two texel loops NIR does not unroll. Unsplit, the 256-wide head of
// the first case stopped at ~1970 keys on llvmpipe (its 65535-iteration loop
// limit) and returned garbage; the rest cover masks, batches and the tails.
TEST(Attention, LongKeySequencesMatchReference) {
  const std::vector<Case> cases = {
      {{{32, 256}, {2100, 256}, {2100, 256}, {}}, {{"heads", "1"}}},
      {{{4, 1024}, {5003, 1024}, {5003, 1024}, {}}, {{"heads", "4"}}},      // fusion, text to image
      {{{9, 192}, {3001, 192}, {3001, 192}, {9, 3001}}, {{"heads", "1"}}},  // D 192, shared mask
      {{{6, 128}, {701, 128}, {701, 128}, {2, 6, 701}}, {{"heads", "2"}}},  // per-head mask, 3 splits
      {{{2 * 5, 64}, {2 * 1501, 64}, {2 * 1501, 64}, {5, 1501}}, {{"heads", "2"}, {"batch", "2"}}},
      {{{1, 4}, {9000, 4}, {9000, 4}, {}}, {{"heads", "1"}}},  // D 4, many splits of one query
  };
  for (const Case& c : cases) EXPECT_TRUE(test::parity("attention", c, kBound, testing::test_seed()));
}

// Self-attention with q and k in one [B·L, 2·H·D] tensor (each row's q, then
// its k; k absent), as the model graphs' stacked q/k linear writes them.
TEST(Attention, QAndKInOneTensorMatchReference) {
  const std::vector<Case> cases = {
      {{{1, 64}, {}, {1, 32}, {}}, {{"heads", "1"}}},
      {{{43, 512}, {}, {43, 256}, {43, 43}}, {{"heads", "8"}}},
      {{{4 * 43, 128}, {}, {4 * 43, 64}, {43, 43}}, {{"heads", "4"}, {"batch", "4"}}},  // hands, D 16
      {{{3 * 9, 192}, {}, {3 * 9, 96}, {3, 9, 9}}, {{"heads", "3"}, {"batch", "3"}}},   // per-head mask
      {{{300, 64}, {}, {300, 32}, {}}, {{"heads", "4"}}},                               // D 8
  };
  for (const Case& c : cases) EXPECT_TRUE(test::parity("attention", c, kBound, testing::test_seed()));
}

// ... and exactly what separate q and k tensors give, on both backends.
TEST(Attention, QAndKInOneTensorEqualSeparateOnes) {
  std::mt19937 rng(testing::test_seed());
  const int64_t L = 2 * 21, HD = 64;
  const HostTensor q = test::random_tensor({L, HD}, rng), k = test::random_tensor({L, HD}, rng);
  const HostTensor v = test::random_tensor({L, HD}, rng);
  HostTensor qk({L, 2 * HD});
  for (int64_t r = 0; r < L; ++r) {
    std::memcpy(qk.f32() + r * 2 * HD, q.f32() + r * HD, size_t(HD) * 4);
    std::memcpy(qk.f32() + r * 2 * HD + HD, k.f32() + r * HD, size_t(HD) * 4);
  }
  const Attrs attrs{{"heads", "4"}, {"batch", "2"}};
  for (auto run : {&test::reference, &test::on_vulkan})
    EXPECT_EQ(test::max_rel_error(run("attention", {qk, HostTensor(), v, HostTensor()}, attrs)[0],
                                  run("attention", {q, k, v, HostTensor()}, attrs)[0]),
              0.0);
  // q rows that are not 2·H·D wide with k absent: a shape error naming q.
  EXPECT_THROW(test::reference("attention", {q, HostTensor(), v, HostTensor()}, attrs), InputError);
}

TEST(Attention, FullyMaskedRowsAreZeroOnBothBackends) {
  std::mt19937 rng(testing::test_seed());
  std::vector<HostTensor> in = {test::random_tensor({5, 64}, rng), test::random_tensor({9, 64}, rng),
                                test::random_tensor({9, 64}, rng), HostTensor({5, 9})};
  for (int64_t i = 0; i < 45; ++i) in[3].f32()[i] = (i / 9 == 2 || i % 9 == 4) ? -INFINITY : 0.f;
  const Attrs attrs{{"heads", "2"}};
  const HostTensor cpu = test::reference("attention", in, attrs)[0];
  const HostTensor vk = test::on_vulkan("attention", in, attrs)[0];
  for (int c = 0; c < 64; ++c) EXPECT_EQ(vk.f32()[2 * 64 + c], 0.f);
  EXPECT_LT(test::max_rel_error(vk, cpu), kBound);
}

// With the keys split, a split whose every key is masked adds nothing and a
// row masked everywhere is still zeros.
TEST(Attention, MaskedSplitsOfLongSequences) {
  std::mt19937 rng(testing::test_seed());
  const int64_t Lq = 5, Lk = 1200, D = 256;
  std::vector<HostTensor> in = {test::random_tensor({Lq, D}, rng), test::random_tensor({Lk, D}, rng),
                                test::random_tensor({Lk, D}, rng), HostTensor({Lq, Lk})};
  for (int64_t i = 0; i < Lq; ++i)
    for (int64_t j = 0; j < Lk; ++j) {
      const bool masked = i == 2 || (i == 3 && j < 900) || (i == 4 && j != Lk - 1);
      in[3].f32()[i * Lk + j] = masked ? -INFINITY : 0.f;
    }
  const Attrs attrs{{"heads", "1"}};
  const HostTensor cpu = test::reference("attention", in, attrs)[0];
  const HostTensor vk = test::on_vulkan("attention", in, attrs)[0];
  for (int64_t c = 0; c < D; ++c) {
    EXPECT_EQ(vk.f32()[2 * D + c], 0.f);
    EXPECT_EQ(vk.f32()[4 * D + c], in[2].f32()[(Lk - 1) * D + c]);  // one key left: its value
  }
  EXPECT_LT(test::max_rel_error(vk, cpu), kBound);
}

TEST(Attention, BadShapesAreInputErrors) {
  EXPECT_THROW(
      test::parity("attention", Case{{{7, 256}, {43, 128}, {43, 128}, {}}, {{"heads", "8"}}}, kBound),
      InputError);
  EXPECT_THROW(
      test::parity("attention", Case{{{7, 256}, {43, 256}, {43, 256}, {43, 7}}, {{"heads", "8"}}}, kBound),
      InputError);
  EXPECT_THROW(
      test::parity("attention", Case{{{7, 250}, {43, 250}, {43, 250}, {}}, {{"heads", "8"}}}, kBound),
      InputError);
}

}  // namespace
}  // namespace scalehp
