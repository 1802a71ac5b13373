// head_fold (kernels/head_fold.cpp): Vulkan against the per-head Eigen
// product, and the definition pinned by a case worked by hand.
#include <gtest/gtest.h>

#include "op_harness.h"

namespace scalehp::test {
namespace {

TEST(HeadFold, MatchesReference) {
  // Dot products of D <= 256 terms of [-1, 1] values in another order than
  // Eigen's: a few float ulps of the largest output, so 1e-5.
  struct C {
    Shape x, w;
    int heads;
    bool transposed;
  };
  for (const C& c :
       {C{{1, 1}, {1, 1}, 1, false}, C{{4, 1024}, {1024, 256}, 4, false}, C{{4, 1024}, {256, 1024}, 4, true},
        C{{5, 21}, {21, 13}, 3, false}, C{{5, 21}, {13, 21}, 3, true}, C{{3, 64}, {64, 1}, 4, false},
        C{{4, 64}, {1, 64}, 4, true}, C{{4, 64}, {64}, 4, true}, C{{7, 10}, {10, 300}, 2, false},
        C{{2, 9}, {1000, 9}, 1, true}}) {
    const Attrs at = {
        {"heads", std::to_string(c.heads)}, {"transposed", c.transposed ? "1" : "0"}, {"scale", "0.37"}};
    EXPECT_TRUE(parity("head_fold", {{c.x, c.w}, at}, 1e-5)) << shape_str(c.x) << " " << shape_str(c.w);
    const int64_t N = c.w.size() == 1 ? 1 : c.w[c.transposed ? 0 : 1];  // with the factor s [N]
    EXPECT_TRUE(parity("head_fold", {{c.x, c.w, {N}}, at}, 1e-5))
        << shape_str(c.x) << " " << shape_str(c.w) << " s";
  }
}

TEST(HeadFold, Definition) {
  // T = 2, H = 2, D = 2: x rows (1 2 | 3 4) and (5 6 | 7 8).
  HostTensor x({2, 4}), w({4, 1}), wt({1, 4});
  const float xv[] = {1, 2, 3, 4, 5, 6, 7, 8}, wv[] = {1, 10, 100, 1000};
  std::copy(xv, xv + 8, x.f32());
  std::copy(wv, wv + 4, w.f32());
  std::copy(wv, wv + 4, wt.f32());
  // Head 0 reads columns 0-1 and w rows 0-1; head 1 columns 2-3 and rows 2-3.
  const std::vector<float> want = {2 * 21, 2 * 65, 2 * 4300,
                                   2 * 8700};  // rows (h0,t0) (h0,t1) (h1,t0) (h1,t1)
  for (const auto& [wt_or_w, tr] : {std::pair<HostTensor*, const char*>{&w, "0"}, {&wt, "1"}}) {
    const auto y =
        reference("head_fold", {x, *wt_or_w}, {{"heads", "2"}, {"scale", "2"}, {"transposed", tr}});
    ASSERT_EQ(y[0].numel(), 4);
    EXPECT_EQ(std::vector<float>(y[0].f32(), y[0].f32() + 4), want) << "transposed=" << tr;
  }
  EXPECT_EQ(reference("head_fold", {x, w}, {{"heads", "2"}})[0].shape, (Shape{4, 1}));
  // The factor s multiplies output column n (transposed: row n).
  HostTensor x2({1, 2}), w2({2, 2}), s2({2});
  const float x2v[] = {1, 2}, w2v[] = {1, 2, 3, 4}, s2v[] = {10, 100};
  std::copy(x2v, x2v + 2, x2.f32());
  std::copy(w2v, w2v + 4, w2.f32());
  std::copy(s2v, s2v + 2, s2.f32());
  const auto ys = reference("head_fold", {x2, w2, s2}, {{"heads", "1"}});  // (1·1 + 2·3, 1·2 + 2·4)
  EXPECT_EQ(std::vector<float>(ys[0].f32(), ys[0].f32() + 2), (std::vector<float>{70, 1000}));
  const auto yt = reference("head_fold", {x2, w2, s2}, {{"heads", "1"}, {"transposed", "1"}});  // rows of w
  EXPECT_EQ(std::vector<float>(yt[0].f32(), yt[0].f32() + 2), (std::vector<float>{50, 1100}));
  EXPECT_THROW(reference("head_fold", {x2, w2, HostTensor({3})}, {{"heads", "1"}}), InputError);
  EXPECT_EQ(reference("head_fold", {x, wt}, {{"heads", "2"}, {"transposed", "1"}})[0].shape, (Shape{1, 4}));
  HostTensor wv4({4});  // a vector is one row, and gives a vector
  std::copy(wv, wv + 4, wv4.f32());
  const auto yv = reference("head_fold", {x, wv4}, {{"heads", "2"}, {"scale", "2"}, {"transposed", "1"}});
  EXPECT_EQ(yv[0].shape, (Shape{4}));
  EXPECT_EQ(std::vector<float>(yv[0].f32(), yv[0].f32() + 4), want);
}

TEST(HeadFold, RejectsShapes) {
  HostTensor x({2, 6}), w({6, 3});
  EXPECT_THROW(reference("head_fold", {x, w}, {{"heads", "4"}}), InputError);  // 6 columns, 4 heads
  EXPECT_THROW(reference("head_fold", {x, w}, {{"heads", "2"}, {"transposed", "1"}}), InputError);
  EXPECT_THROW(reference("head_fold", {x, HostTensor({5, 3})}, {{"heads", "2"}}), InputError);
  EXPECT_THROW(reference("head_fold", {x, w}, {{"heads", "0"}}), InputError);
}

}  // namespace
}  // namespace scalehp::test
