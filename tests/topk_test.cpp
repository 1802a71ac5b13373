// topk and gather_rows: the CPU selection and (below) the Vulkan gather.
#include "topk.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>

#include "error.h"
#include "op_harness.h"
#include "ops_random.h"

namespace scalehp {
namespace {

TEST(TopkReference, BestFirstTiesByIndex) {
  const float s[] = {0.5f, 2.f, -1.f, 2.f, 0.7f, 3.f};
  EXPECT_EQ(topk_indices(s, 6, 4), (std::vector<int>{5, 1, 3, 4}));
  EXPECT_EQ(topk_indices(s, 6, 0), std::vector<int>{});
  EXPECT_THROW(topk_indices(s, 6, 7), InputError);
}

// NaN ranks below every number, ties by index with -inf, and leaves the order
// of the numbers as it is (a comparison with NaN would break nth_element/sort).
TEST(TopkReference, NanRanksLast) {
  const float s[] = {NAN, 0.5f, -INFINITY, NAN, 2.f, -1.f};
  EXPECT_EQ(topk_indices(s, 6, 6), (std::vector<int>{4, 1, 5, 0, 2, 3}));
  EXPECT_EQ(topk_indices(s, 6, 3), (std::vector<int>{4, 1, 5}));
  std::vector<float> many(5000, NAN);
  for (size_t i = 0; i < many.size(); i += 7) many[i] = float(i % 13);
  const std::vector<int> top = topk_indices(many.data(), 5000, 900);
  for (size_t i = 0; i < top.size(); ++i) {
    if (i >= 715) break;  // the 715 numbers first, best first
    EXPECT_FALSE(std::isnan(many[size_t(top[i])])) << i;
    if (i > 0) {
      EXPECT_GE(many[size_t(top[i - 1])], many[size_t(top[i])]) << i;
    }
  }
}

TEST(TopkReference, MatchesFullSort) {
  const RowMatrix s = testing::random_matrix(1, 3000);
  const std::vector<int> top = topk_indices(s.data(), 3000, 900);
  std::vector<float> sorted(s.data(), s.data() + 3000);
  std::sort(sorted.begin(), sorted.end(), std::greater<float>());
  for (int i = 0; i < 900; ++i) ASSERT_EQ(s(0, top[i]), sorted[i]);
}

TEST(GatherRowsReference, CopiesRowsAndChecksIndices) {
  const RowMatrix x = testing::random_matrix(7, 3);
  const RowMatrix y = gather_rows_reference(x, {6, 0, 6});
  EXPECT_EQ(y.row(0), x.row(6));
  EXPECT_EQ(y.row(1), x.row(0));
  EXPECT_EQ(y.row(2), x.row(6));
  EXPECT_THROW(gather_rows_reference(x, {7}), InputError);
}

// ---- Vulkan vs the Eigen reference ----

// A copy: the bound is 0.
TEST(GatherRows, MatchesReference) {
  using test::Case;
  for (const Case& c :
       std::vector<Case>{{{{1, 1}, {1}}}, {{{43, 7}, {300}}}, {{{1000, 256}, {900}}}, {{{7, 3}, {43}}}})
    EXPECT_TRUE(test::parity("gather_rows", c, 0.0, testing::test_seed()));
}

// An index outside [0, S) is refused by both backends in the reference's words, as the
// input is set (`scalehp op gather_rows --backend vulkan` gave rows of NaN and exit 0),
// and as the node is added where the indices are a weight.
TEST(GatherRows, AnIndexOutOfRangeIsRefusedOnBothBackends) {
  std::mt19937 rng(31);
  const HostTensor x = test::random_tensor({7, 3}, rng);
  for (int32_t bad : {-1, 7, 100000}) {
    HostTensor idx({4}, DType::I32);
    const int32_t rows[4] = {2, bad, 0, 6};
    for (int i = 0; i < 4; ++i) idx.i32()[i] = rows[i];
    const std::string want = "gather_rows: index " + std::to_string(bad) + " is outside [0, 7)";
    EXPECT_TRUE(test::refused_with([&] { test::on_vulkan("gather_rows", {x, idx}, {}); }, want)) << bad;
    EXPECT_TRUE(test::refused_with([&] { test::reference("gather_rows", {x, idx}, {}); }, want)) << bad;
    const OpDef& def = get_op("gather_rows");
    test::Case as_weight{{{7, 3}, {4}}, {}, {"idx"}};
    EXPECT_TRUE(test::refused_with([&] { test::op_graph(def, as_weight, {x, idx}); }, want)) << bad;
  }
}

}  // namespace
}  // namespace scalehp
