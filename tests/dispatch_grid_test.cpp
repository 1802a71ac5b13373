// Ops whose workgroup count passes the 65535 one grid dimension holds (the
// minimum of maxComputeWorkGroupCount, lavapipe's too) spread it over a second
// dimension (kernels/dispatch_grid.h flat_grid, kernels/rowwise.h row_grid) and
// index rows as gid.y · groups_x + gid.x: a case for each such op just past the
// limit, its last rows in the second grid row. Bounds are those of each op's own tests.
#include "op_harness.h"

namespace scalehp::test {
namespace {

TEST(DispatchGrid, RowOpsPastOneGridDimension) {
  // 8 rows per workgroup: 530001 rows are 66251 workgroups.
  EXPECT_TRUE(parity("layernorm", {{{530001, 4}, {4}, {4}}, {}, {"gamma", "beta"}}, 1e-5));  // vec4
  EXPECT_TRUE(parity("layernorm", {{{530001, 5}, {5}, {5}, {530001, 5}}}, 1e-5));            // scalar
  EXPECT_TRUE(parity("softmax", {{{530001, 17}, {17}}}, 1e-5));  // a subgroup per row, 8 rows a group
}

TEST(DispatchGrid, FlatOpsPastOneGridDimension) {
  // 64 invocations per workgroup: more than 65535 · 64 = 4194240 invocations.
  EXPECT_TRUE(parity("box_refine", {{{1050001, 4}, {1050001, 4}}}, 1e-5));        // N·4
  EXPECT_TRUE(parity("gather_rows", {{{20001, 256}, {20001}}}, 0.0));             // K·C
  EXPECT_TRUE(parity("pos_sine_boxes", {{{20001, 4}}}, 2e-6));                    // N·4·64
  EXPECT_TRUE(parity("pos_sine2d", {{{1, 300, 301}}, {{"feats", "64"}}}, 2e-6));  // H·W·64
}

TEST(DispatchGrid, HeadFoldMsDeformAndSwinPastOneGridDimension) {
  // head_fold: H·T·N invocations of 64 a workgroup (4 · 1025 · 1025).
  EXPECT_TRUE(parity("head_fold", {{{1025, 32}, {32, 1025}}, {{"heads", "4"}, {"scale", "0.37"}}}, 1e-5));
  // The samplers: Lq·M invocations, 8 a workgroup (65600 · 8), and 1 for the projecting one (8200 · 8).
  EXPECT_TRUE(parity("msdeform_attn", {{{35, 8, 4}, {1, 2}, {65600, 8, 1, 1, 2}, {65600, 8, 1, 1}}}, 1e-4));
  const Attrs sampler{{"heads", "8"}, {"points", "1"}};
  EXPECT_TRUE(
      parity("msdeform_sample", {{{35, 32}, {1, 2}, {65600, 16}, {65600, 8}, {65600, 1, 2}}, sampler}, 1e-4));
  EXPECT_TRUE(parity(
      "msdeform_sample_proj",
      {{{35, 32}, {1, 2}, {8200, 16}, {8200, 8}, {8200, 1, 4}, {32, 32}, {32}}, sampler, {"weight", "bias"}},
      1e-4));
  // Swin's gathers: one vec4 an invocation, 64 a workgroup; 67081 window rows of 256 channels.
  const Attrs map{{"H", "259"}, {"W", "259"}, {"shift", "3"}, {"window", "7"}};
  EXPECT_TRUE(parity("swin_window_partition", {{{259 * 259, 256}}, map}, 0.0));
  EXPECT_TRUE(parity("swin_window_reverse", {{{67081, 256}}, map}, 0.0));
  EXPECT_TRUE(parity("swin_patch_merge", {{{260 * 260, 256}}, {{"H", "260"}, {"W", "260"}}}, 0.0));
}

}  // namespace
}  // namespace scalehp::test
