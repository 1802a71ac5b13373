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

}  // namespace
}  // namespace scalehp::test
