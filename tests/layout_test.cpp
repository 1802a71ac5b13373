// Layout ops (kernels/layout.cpp): Vulkan against the plain copy, and the
// definitions pinned by small hand-made cases. The copies are exact, so the
// bound is 0.
#include <gtest/gtest.h>

#include "op_harness.h"

namespace scalehp::test {
namespace {

HostTensor iota(Shape s) {
  HostTensor t(s);
  for (int64_t i = 0; i < t.numel(); ++i) t.f32()[i] = float(i);
  return t;
}

std::vector<float> values(const HostTensor& t) { return {t.f32(), t.f32() + t.numel()}; }

TEST(Layout, TransposeMatchesReference) {
  for (Shape s : {Shape{1, 7}, Shape{43, 5}, Shape{97, 130}, Shape{300, 1}})
    EXPECT_TRUE(parity("transpose", {{s}}, 0.0));
  const auto y = reference("transpose", {iota({2, 3})}, {});
  EXPECT_EQ(y[0].shape, (Shape{3, 2}));
  EXPECT_EQ(values(y[0]), (std::vector<float>{0, 3, 1, 4, 2, 5}));
  // Tokens [H·W, C] to a map [C, H, W] and back.
  EXPECT_TRUE(parity("transpose", {{{35, 6}}, {{"shape", "6,5,7"}}}, 0.0));
  EXPECT_TRUE(parity("transpose", {{{6, 5, 7}}}, 0.0));
  const auto m = reference("transpose", {iota({2, 1, 3})}, {{"shape", "3,2"}});
  EXPECT_EQ(values(m[0]), (std::vector<float>{0, 3, 1, 4, 2, 5}));
  // Blocks moved whole: [R, C, B] -> [C, R, B] (heads x tokens x columns).
  for (Shape s : {Shape{4, 4, 256}, Shape{3, 5, 7}, Shape{1, 9, 2}, Shape{9, 1, 2}, Shape{2, 300, 3}})
    EXPECT_TRUE(parity("transpose", {{s}, {{"inner", std::to_string(s[2])}}}, 0.0)) << shape_str(s);
  EXPECT_TRUE(parity("transpose", {{{4, 12}}, {{"inner", "3"}, {"shape", "4,12"}}}, 0.0));
  const auto b = reference("transpose", {iota({2, 3, 2})}, {{"inner", "2"}});
  EXPECT_EQ(b[0].shape, (Shape{3, 2, 2}));
  EXPECT_EQ(values(b[0]), (std::vector<float>{0, 1, 6, 7, 2, 3, 8, 9, 4, 5, 10, 11}));
  EXPECT_THROW(reference("transpose", {iota({2, 3, 2})}, {{"inner", "4"}}), InputError);
}

TEST(Layout, SliceMatchesReference) {
  EXPECT_TRUE(parity("slice", {{{43, 9}}, {{"axis", "0"}, {"start", "1"}, {"length", "21"}}}, 0.0));
  EXPECT_TRUE(parity("slice", {{{43, 9}}, {{"axis", "1"}, {"start", "3"}, {"length", "5"}}}, 0.0));
  EXPECT_TRUE(parity("slice", {{{7, 300}}, {{"axis", "1"}, {"start", "0"}, {"length", "299"}}}, 0.0));
  const auto y = reference("slice", {iota({3, 4})}, {{"axis", "1"}, {"start", "1"}, {"length", "2"}});
  EXPECT_EQ(values(y[0]), (std::vector<float>{1, 2, 5, 6, 9, 10}));
  EXPECT_THROW(reference("slice", {iota({3, 4})}, {{"axis", "0"}, {"start", "2"}, {"length", "2"}}), InputError);
}

TEST(Layout, ConcatMatchesReference) {
  EXPECT_TRUE(parity("concat", {{{3, 5}, {21, 5}, {21, 5}}, {{"axis", "0"}}}, 0.0));
  EXPECT_TRUE(parity("concat", {{{43, 2}, {43, 2}}, {{"axis", "1"}}}, 0.0));
  EXPECT_TRUE(parity("concat", {{{6, 7}, {6, 1}, {6, 3}, {6, 9}}, {{"axis", "1"}}}, 0.0));
  const auto y = reference("concat", {iota({2, 1}), iota({2, 2})}, {{"axis", "1"}});
  EXPECT_EQ(values(y[0]), (std::vector<float>{0, 0, 1, 1, 2, 3}));
  EXPECT_THROW(reference("concat", {iota({2, 1}), iota({3, 2})}, {{"axis", "1"}}), InputError);
}

// A dispatch grid holds at most 65535 workgroups in y (rows) and z (batches); past
// that the shader loops over the rest. Copies of 66000 to 140000 rows or batches,
// for each op, with sizes of 1 and non-multiples of the 64 lanes.
TEST(Layout, MoreRowsOrBatchesThanADispatchGridHolds) {
  EXPECT_TRUE(parity("transpose", {{{2, 70001}}}, 0.0));                       // 70001 rows of 2
  EXPECT_TRUE(parity("transpose", {{{1, 140000}}}, 0.0));                      // two passes of the grid
  EXPECT_TRUE(parity("transpose", {{{70001, 1, 3}}, {{"inner", "3"}}}, 0.0));  // 70001 batches
  EXPECT_TRUE(parity("transpose", {{{66000, 2, 1}}, {{"inner", "1"}, {"shape", "2,66000"}}}, 0.0));
  EXPECT_TRUE(parity("slice", {{{70001, 3}}, {{"axis", "0"}, {"start", "1"}, {"length", "69999"}}}, 0.0));
  EXPECT_TRUE(parity("slice", {{{70001, 5}}, {{"axis", "1"}, {"start", "2"}, {"length", "1"}}}, 0.0));
  EXPECT_TRUE(parity("concat", {{{70001, 2}, {70001, 1}}, {{"axis", "1"}}}, 0.0));
  EXPECT_TRUE(parity("concat", {{{66000, 1}, {5, 1}}, {{"axis", "0"}}}, 0.0));
  EXPECT_TRUE(parity("reshape", {{{70001, 2}}, {{"shape", "2,70001"}}}, 0.0));
}

TEST(Layout, ReshapeMatchesReference) {
  EXPECT_TRUE(parity("reshape", {{{12, 35}}, {{"shape", "420,1"}}}, 0.0));
  EXPECT_TRUE(parity("reshape", {{{5000, 3}}, {{"shape", "3,5000"}}}, 0.0));
  EXPECT_THROW(reference("reshape", {iota({2, 3})}, {{"shape", "4,2"}}), InputError);
}

}  // namespace
}  // namespace scalehp::test
