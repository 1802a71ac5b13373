// Swin helpers: hand-checked index conventions of the Eigen references, and
// (below) the Vulkan shaders against them.
#include "swin.h"

#include <gtest/gtest.h>

#include <string>
#include <tuple>

#include "attention.h"
#include "backend_vulkan.h"
#include "error.h"
#include "graph.h"
#include "op_harness.h"
#include "ops_random.h"

namespace scalehp {
namespace {

using testing::random_matrix;

// x[i·W + j] = (100·i + j) in one channel.
RowMatrix coordinate_map(int H, int W) {
  RowMatrix x(H * W, 1);
  for (int i = 0; i < H; ++i)
    for (int j = 0; j < W; ++j) x(i * W + j, 0) = float(100 * i + j);
  return x;
}

TEST(SwinReference, PartitionPadsShiftsAndOrdersWindows) {
  // 3×5 map, window 2 → padded 4×6, 2×3 windows; shift 1.
  const RowMatrix x = coordinate_map(3, 5);
  const RowMatrix w0 = swin_window_partition_reference(x, 3, 5, 2, 0);
  ASSERT_EQ(w0.rows(), 6 * 4);
  // Window 1 (row 0, column 1) holds (0,2) (0,3) (1,2) (1,3).
  EXPECT_EQ(w0(4, 0), 2);
  EXPECT_EQ(w0(5, 0), 3);
  EXPECT_EQ(w0(6, 0), 102);
  EXPECT_EQ(w0(7, 0), 103);
  // Window 5 (row 1, column 2): (2,4) (2,5)=pad (3,4)=pad (3,5)=pad.
  EXPECT_EQ(w0(20, 0), 204);
  EXPECT_EQ(w0(21, 0), 0);
  EXPECT_EQ(w0(22, 0), 0);
  // Shift 1 = roll by −1: window 0 holds padded-map (1,1) (1,2) (2,1) (2,2).
  const RowMatrix w1 = swin_window_partition_reference(x, 3, 5, 2, 1);
  EXPECT_EQ(w1(0, 0), 101);
  EXPECT_EQ(w1(3, 0), 202);
  // Last window wraps around: (3,5)=pad (3,0)=pad (0,5)=pad (0,0).
  EXPECT_EQ(w1(23, 0), 0);
  EXPECT_EQ(w1(20, 0), 0);
  // Window 2 (row 0, column 2): (1,5)=pad (1,0) (2,5)=pad (2,0).
  EXPECT_EQ(w1(9, 0), 100);
  EXPECT_EQ(w1(11, 0), 200);
}

TEST(SwinReference, ReverseUndoesPartition) {
  for (int shift : {0, 3}) {
    const int H = 9, W = 16;
    const RowMatrix x = random_matrix(H * W, 5);
    const RowMatrix win = swin_window_partition_reference(x, H, W, 7, shift);
    EXPECT_EQ(win.rows(), 2 * 3 * 49);
    EXPECT_EQ(swin_window_reverse_reference(win, H, W, 7, shift), x);
  }
}

TEST(SwinReference, RelativeBiasIndex) {
  // table[idx, h] = idx + 1000·h, so the bias reveals the index.
  RowMatrix table(169, 2);
  for (int i = 0; i < 169; ++i) table.row(i) << float(i), float(1000 + i);
  const RowMatrix bias = swin_relative_bias_reference(table, 7);
  ASSERT_EQ(bias.rows(), 2 * 49);
  // query (0,0), key (0,0): dy = dx = 0 → (6)·13 + 6 = 84
  EXPECT_EQ(bias(0, 0), 84);
  // query (2,5) = 19, key (4,1) = 29: dy = −2, dx = 4 → 4·13 + 10 = 62
  EXPECT_EQ(bias(19, 29), 62);
  // query (6,6) = 48, key (0,0): dy = dx = 6 → 12·13 + 12 = 168; head 1
  EXPECT_EQ(bias(49 + 48, 0), 1168);
  EXPECT_EQ(bias(0, 48), 0);
}

TEST(SwinReference, ShiftMaskRegions) {
  // 14×14 padded map, window 7, shift 3: 4 windows.
  const RowMatrix mask = swin_shift_mask_reference(14, 14, 7, 3);
  ASSERT_EQ(mask.rows(), 4 * 49);
  // Window 0 lies in region 0 entirely: no mask.
  EXPECT_EQ(mask.topRows(49).cwiseAbs().maxCoeff(), 0.f);
  // Window 3 (bottom right): rows 7..13 split into [7,11) and [11,14), same for columns.
  // token (0,0) vs (0,3): same regions (columns 7 and 10) → 0; vs (0,4) (column 11) → −100.
  EXPECT_EQ(mask(3 * 49 + 0, 3), 0.f);
  EXPECT_EQ(mask(3 * 49 + 0, 4), -100.f);
  EXPECT_EQ(mask(3 * 49 + 0, 4 * 7), -100.f);
  EXPECT_EQ(mask(3 * 49 + 4 * 7 + 4, 6 * 7 + 6), 0.f);
  // No shift, no mask.
  EXPECT_EQ(swin_shift_mask_reference(14, 14, 7, 0).cwiseAbs().maxCoeff(), 0.f);
}

TEST(SwinReference, WindowAttentionIsAttentionWithBiasAndMask) {
  const int H = 10, W = 8, ws = 7, heads = 3, D = 4, C = heads * D;
  const SwinWindows s = swin_windows(H, W, ws);
  const RowMatrix qkv = random_matrix(s.count() * 49, 3 * C), table = random_matrix(169, heads);
  const RowMatrix out = swin_window_attention_reference(qkv, table, heads, H, W, ws, 3);
  const RowMatrix bias = swin_relative_bias_reference(table, ws);
  const RowMatrix mask = swin_shift_mask_reference(s.Hp, s.Wp, ws, 3);
  for (int w = 0; w < s.count(); ++w) {
    const RowMatrix rows = qkv.middleRows(w * 49, 49);
    RowMatrix m(heads * 49, 49);
    for (int h = 0; h < heads; ++h)
      m.middleRows(h * 49, 49) = bias.middleRows(h * 49, 49) + mask.middleRows(w * 49, 49);
    const RowMatrix expect =
        attention_reference(rows.leftCols(C), rows.middleCols(C, C), rows.rightCols(C), heads, &m);
    EXPECT_LT(testing::max_rel_error(out.middleRows(w * 49, 49), expect), 1e-5);
  }
}

TEST(SwinReference, PatchMergePhaseOrder) {
  const RowMatrix x = coordinate_map(3, 5);
  const RowMatrix y = swin_patch_merge_reference(x, 3, 5);
  ASSERT_EQ(y.rows(), 2 * 3);
  ASSERT_EQ(y.cols(), 4);
  // Output (0,1): phases (0,0)=(0,2), (1,0)=(1,2), (0,1)=(0,3), (1,1)=(1,3).
  EXPECT_EQ(y(1, 0), 2);
  EXPECT_EQ(y(1, 1), 102);
  EXPECT_EQ(y(1, 2), 3);
  EXPECT_EQ(y(1, 3), 103);
  // Output (1,2): (2,4), (3,4)=pad, (2,5)=pad, (3,5)=pad.
  EXPECT_EQ(y(5, 0), 204);
  EXPECT_EQ(y.row(5).tail(3).cwiseAbs().maxCoeff(), 0.f);
}

// ---- Vulkan vs the Eigen reference ----

using test::Case;

Attrs map(int H, int W, int shift, int window = 7) {
  return {{"H", std::to_string(H)},
          {"W", std::to_string(W)},
          {"shift", std::to_string(shift)},
          {"window", std::to_string(window)}};
}

int64_t window_rows(int H, int W, int ws = 7) { return int64_t(swin_windows(H, W, ws).count()) * ws * ws; }

// Gathers copy values: the bound is 0.
TEST(SwinWindowPartition, MatchesReference) {
  for (auto [H, W, C, shift] :
       {std::tuple{1, 1, 4, 0}, {7, 7, 8, 3}, {10, 8, 12, 3}, {43, 30, 96, 3}, {9, 16, 4, 0}})
    EXPECT_TRUE(test::parity("swin_window_partition", Case{{{H * W, C}}, map(H, W, shift)}, 0.0,
                             testing::test_seed()));
}

TEST(SwinWindowReverse, MatchesReference) {
  for (auto [H, W, C, shift] : {std::tuple{1, 1, 4, 0}, {10, 8, 12, 3}, {43, 30, 96, 3}, {6, 13, 8, 2}})
    EXPECT_TRUE(test::parity("swin_window_reverse", Case{{{window_rows(H, W), C}}, map(H, W, shift)}, 0.0,
                             testing::test_seed()));
  // 4×4 windows, shift 2.
  EXPECT_TRUE(test::parity("swin_window_reverse", Case{{{window_rows(9, 6, 4), 8}}, map(9, 6, 2, 4)}, 0.0,
                           testing::test_seed()));
}

TEST(SwinPatchMerge, MatchesReference) {
  for (auto [H, W, C] : {std::tuple{1, 1, 4}, {7, 43, 8}, {8, 6, 96}, {13, 1, 12}})
    EXPECT_TRUE(test::parity("swin_patch_merge",
                             Case{{{H * W, C}}, {{"H", std::to_string(H)}, {"W", std::to_string(W)}}}, 0.0,
                             testing::test_seed()));
}

// Bound 1e-4: a softmax-weighted sum over the 49 keys of a window (reduction),
// summed in another order than Eigen's GEMMs. Measured ~1e-6.
TEST(SwinWindowAttention, MatchesReference) {
  for (auto [H, W, heads, D, shift] : {std::tuple{7, 7, 1, 4, 0},
                                       {10, 8, 3, 4, 3},
                                       {15, 15, 3, 32, 3},
                                       {9, 16, 2, 8, 0},
                                       {20, 13, 6, 32, 3}}) {
    Attrs a = map(H, W, shift);
    a.set("heads", heads);
    EXPECT_TRUE(test::parity("swin_window_attention",
                             Case{{{window_rows(H, W), 3 * heads * D}, {169, heads}}, a}, 1e-4,
                             testing::test_seed()));
  }
}

// Every window size the kernel takes (1 to 7), each shifted by up to ws − 1, on
// maps that are not multiples of it, and maps smaller than one window (padded).
TEST(SwinWindowAttention, EveryWindowSizeAndMapsSmallerThanAWindow) {
  for (int ws = 1; ws <= 7; ++ws)
    for (auto [H, W, shift] : {std::tuple{2 * ws + 1, ws + 2, ws / 2},
                               {ws, 3 * ws - 1, ws - 1},
                               {1, 2, 0},
                               {ws > 1 ? ws - 1 : 1, 1, 0}}) {
      SCOPED_TRACE("window " + std::to_string(ws) + ", " + std::to_string(H) + "x" + std::to_string(W) +
                   " shift " + std::to_string(shift));
      Attrs a = map(H, W, shift, ws);
      a.set("heads", 2);
      const int64_t table = int64_t(2 * ws - 1) * (2 * ws - 1);
      EXPECT_TRUE(test::parity("swin_window_attention",
                               Case{{{window_rows(H, W, ws), 3 * 2 * 8}, {table, 2}}, a}, 1e-4));
      EXPECT_TRUE(test::parity("swin_window_partition", Case{{{H * W, 8}}, map(H, W, shift, ws)}, 0.0));
      EXPECT_TRUE(
          test::parity("swin_window_reverse", Case{{{window_rows(H, W, ws), 8}}, map(H, W, shift, ws)}, 0.0));
    }
}

TEST(Swin, BadShapesAreInputErrors) {
  EXPECT_THROW(test::parity("swin_window_partition", Case{{{50, 4}}, map(7, 7, 0)}, 0.0), InputError);
  EXPECT_THROW(test::parity("swin_window_partition", Case{{{49, 4}}, map(7, 7, 7)}, 0.0), InputError);
  Attrs a = map(7, 7, 3);
  a.set("heads", 3);
  EXPECT_THROW(test::parity("swin_window_attention", Case{{{49, 36}, {168, 3}}, a}, 1e-4), InputError);
  Attrs big = map(8, 8, 0, 8);  // windows above 7 are refused by the Vulkan kernel
  big.set("heads", 3);
  EXPECT_THROW(test::parity("swin_window_attention", Case{{{64, 36}, {225, 3}}, big}, 1e-4), InputError);
  // Smaller windows work: 4×4 with shift 2.
  Attrs small = map(9, 6, 2, 4);
  small.set("heads", 2);
  EXPECT_TRUE(test::parity("swin_window_attention", Case{{{window_rows(9, 6, 4), 24}, {49, 2}}, small}, 1e-4,
                           testing::test_seed()));
  EXPECT_THROW(test::parity("swin_window_partition", Case{{{49, 6}}, map(7, 7, 0)}, 0.0),
               InputError);  // C % 4 on Vulkan
}

// A node that throws while the Vulkan backend records (here a window the kernel does not
// take) left the sequence half-recorded, and the next run() submitted it: no error, and the
// outputs as the nodes before it left them (the probe's model gave 10 hands of score 0.5
// on every image after the first). Every run now throws alike.
TEST(Swin, AVulkanRecordingThatFailsIsNotRunNextTime) {
  Attrs big = map(8, 8, 0, 8);
  big.set("heads", 3);
  Graph g;
  const TensorId qkv = g.input("qkv", {64, 36});
  const TensorId table = g.input("table", {225, 3});
  const TensorId before = g.add("relu", {qkv}, {}, "before")[0];  // recorded before the refusal
  g.keep(g.add("swin_window_attention", {before, table}, big, "out")[0]);
  std::mt19937 rng(3);
  VulkanBackend vk(test::context(), g);
  vk.set_input("qkv", test::random_tensor({64, 36}, rng));
  vk.set_input("table", test::random_tensor({225, 3}, rng));
  for (int run = 0; run < 3; ++run) {
    try {
      vk.run();
      ADD_FAILURE() << "run " << run << " of a graph whose recording fails did not throw";
    } catch (const InputError& e) {
      EXPECT_NE(std::string(e.what()).find("supports windows up to 7, got 8"), std::string::npos) << e.what();
    }
  }
  EXPECT_EQ(vk.recordings(), 0);
}

// Maps and windows whose padded token count overflows an int were computed in
// int: a segfault, a wrapped shape, or a run with exit 0. Windows the CPU
// reference cannot hold a bias for failed as a bare bad_alloc.
TEST(Swin, MapsPastAnIntAndHugeWindowsAreInputErrors) {
  EXPECT_THROW(swin_windows(2147483647, 1, 7), InputError);
  EXPECT_THROW(swin_windows(3, 4, 2147483647), InputError);
  EXPECT_THROW(swin_windows(65536, 65536, 7), InputError);
  EXPECT_THROW(swin_windows(46341, 46340, 7), InputError);  // padded to 46347x46340 > 2^31-1
  const SwinWindows edge = swin_windows(46340, 46340, 7);   // 46340^2 = 2147395600 fits
  EXPECT_EQ(edge.Hp, 46340);
  EXPECT_EQ(edge.count(), 6620 * 6620);
  const int ws = 300;
  const RowMatrix qkv = random_matrix(ws * ws, 3);
  const RowMatrix table = random_matrix((2 * ws - 1) * (2 * ws - 1), 1);
  RowMatrix out(ws * ws, 1);
  try {
    swin_window_attention_reference(qkv, table, 1, ws, ws, ws, 0, out);
    ADD_FAILURE() << "a 300x300 window ran";
  } catch (const InputError& e) {
    EXPECT_NE(std::string(e.what()).find("window 300"), std::string::npos) << e.what();
  }
}

// The bias is read from the table per head, not made once as [heads*N, N]: a window and head
// count a configuration allows (33 and 256: 3e8 bias floats) runs, with the values of the
// bias made whole (WindowAttentionIsAttentionWithBiasAndMask checks them at small sizes).
TEST(Swin, ManyHeadsOfALargeWindowNeedNoWholeBias) {
  const int ws = 33, heads = 256, N = ws * ws;
  const RowMatrix qkv = random_matrix(N, 3 * heads);
  const RowMatrix table = random_matrix((2 * ws - 1) * (2 * ws - 1), heads);
  const RowMatrix out = swin_window_attention_reference(qkv, table, heads, ws, ws, ws, 0);
  ASSERT_TRUE(out.allFinite());
  // Head 7 alone (D = 1): softmax(q k^T + bias) v with its bias made whole.
  const RowMatrix bias = swin_relative_bias_reference(table.middleCols(7, 1), ws);
  RowMatrix scores = qkv.col(7) * qkv.col(heads + 7).transpose();
  scores += bias;
  softmax_rows_inplace(scores);
  const RowMatrix head = scores * qkv.col(2 * heads + 7);
  EXPECT_LE((head - out.col(7)).cwiseAbs().maxCoeff(), 1e-6f);
}

}  // namespace
}  // namespace scalehp
