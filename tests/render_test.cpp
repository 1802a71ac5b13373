// The pictures draw the hands where they are: skeleton pixels appear at the
// joints in the overlay, and the metric views are drawn even with no hands.
#include "render.h"

#include <gtest/gtest.h>

#include <limits>
#include <opencv2/imgcodecs.hpp>
#include <random>

#include "error.h"

namespace {

scalehp::HandResult straight_hand(double u0, double v0) {
  scalehp::HandResult h;
  h.score = 0.9f;
  h.box = {u0 - 30, v0 - 80, u0 + 30, v0 + 5};
  for (int j = 0; j < scalehp::kNumJoints; ++j) {
    const int finger = j == 0 ? 0 : (j - 1) / 4, k = j == 0 ? 0 : (j - 1) % 4 + 1;
    h.joints_2d[j] = {u0 + (finger - 2) * 10.0, v0 - 15.0 * k};
    h.joints_cam[j] = {0.01 * (finger - 2), -0.02 * k, 0.5 + 0.001 * j};
  }
  h.scale = 0.037;
  h.root_cam = h.joints_cam[0];
  return h;
}

TEST(Render, OverlayDrawsSkeletonOnTheImage) {
  scalehp::RgbImage img;
  img.width = 320;
  img.height = 240;
  img.rgb.assign(size_t(320) * 240 * 3, 30);
  const cv::Mat out = scalehp::draw_overlay(img, {straight_hand(160, 200)});
  ASSERT_EQ(out.cols, 320);
  ASSERT_EQ(out.rows, 240);
  // The middle finger's tip (joint 12 at (160, 140)) is drawn, a far corner is not.
  EXPECT_NE(out.at<cv::Vec3b>(140, 160), cv::Vec3b(30, 30, 30));
  EXPECT_EQ(out.at<cv::Vec3b>(235, 5), cv::Vec3b(30, 30, 30));
}

TEST(Render, MetricViewsWithAndWithoutHands) {
  const cv::Mat empty = scalehp::draw_metric_views({});
  const cv::Mat one = scalehp::draw_metric_views({straight_hand(0, 0)});
  ASSERT_EQ(empty.size(), one.size());
  EXPECT_GT(cv::norm(empty, one, cv::NORM_L1), 0.0);
  scalehp::HandResult d = straight_hand(0, 0);
  d.degenerate = true;
  const cv::Mat skipped = scalehp::draw_metric_views({d});
  EXPECT_EQ(cv::norm(empty, skipped, cv::NORM_L1), 0.0);
}

// A hand solved far away, or with joints far apart, drew a 200-mm grid over its whole window:
// 5 million lines and labels for one joint 1000 km off (minutes), and no end where g += 200
// no longer moves g (joints past ~1e15 m) or a joint is infinite. The grid now has a dozen
// lines whatever the window, and a joint that cannot be drawn leaves its hand out.
TEST(Render, MetricViewsOfHandsFarAwayOrNotFiniteAreDrawnWithABoundedGrid) {
  const cv::Mat empty = scalehp::draw_metric_views({});
  for (double x : {1e3, 1e6, 1e12, 9e14}) {  // metres: one joint off, a window of as many
    scalehp::HandResult far = straight_hand(0, 0);
    far.joints_cam[20][0] = x;
    EXPECT_GT(cv::norm(empty, scalehp::draw_metric_views({far}), cv::NORM_L1), 0.0) << x;
    scalehp::HandResult there = straight_hand(0, 0);  // every joint there: a hand-sized window
    for (auto& j : there.joints_cam) j = {j[0] + x, j[1], j[2] + x};
    EXPECT_GT(cv::norm(empty, scalehp::draw_metric_views({there}), cv::NORM_L1), 0.0) << x;
  }
  for (double bad : {1e16, 1e300, std::numeric_limits<double>::infinity(),
                     -std::numeric_limits<double>::infinity(), std::numeric_limits<double>::quiet_NaN()}) {
    scalehp::HandResult h = straight_hand(0, 0);
    h.joints_cam[7][2] = bad;
    EXPECT_EQ(cv::norm(empty, scalehp::draw_metric_views({h}), cv::NORM_L1), 0.0) << bad;
    // and beside a hand that can be drawn, the picture is that hand's alone
    EXPECT_EQ(cv::norm(scalehp::draw_metric_views({straight_hand(0, 0)}),
                       scalehp::draw_metric_views({h, straight_hand(0, 0)}), cv::NORM_L1),
              0.0)
        << bad;
  }
}

}  // namespace

// infer's --out pictures are written with libpng itself (cv::imencode would load OpenCV's
// imgcodecs, and GDAL with it, into every run): the same bytes as OpenCV's default PNG
// writer, whose settings encode_png copies, and the same pixels back, at awkward sizes.
TEST(Render, PngIsWhatOpenCvWritesAndDecodesToThePicture) {
  std::mt19937 rng(11);
  for (const cv::Size size : {cv::Size(1, 1), cv::Size(3, 257), cv::Size(641, 2), cv::Size(333, 187)}) {
    cv::Mat bgr(size, CV_8UC3);
    std::uniform_int_distribution<int> byte(0, 255);
    for (int y = 0; y < bgr.rows; ++y)
      for (int x = 0; x < bgr.cols * 3; ++x)
        bgr.ptr<uint8_t>(y)[x] = uint8_t(y < bgr.rows / 2 ? byte(rng) : x / 7);
    const std::vector<uint8_t> png = scalehp::encode_png(bgr);
    std::vector<uint8_t> opencv;
    ASSERT_TRUE(cv::imencode(".png", bgr, opencv));
    EXPECT_EQ(png, opencv) << size;
    const cv::Mat back = cv::imdecode(png, cv::IMREAD_UNCHANGED);
    ASSERT_EQ(back.type(), CV_8UC3) << size;
    EXPECT_EQ(cv::norm(back, bgr, cv::NORM_INF), 0) << size;
  }
  // A view into a larger picture (rows not contiguous) is written as the view.
  cv::Mat big(40, 50, CV_8UC3, cv::Scalar(1, 2, 3));
  big(cv::Rect(10, 5, 7, 9)).setTo(cv::Scalar(200, 100, 50));
  const cv::Mat back = cv::imdecode(scalehp::encode_png(big(cv::Rect(10, 5, 7, 9))), cv::IMREAD_UNCHANGED);
  EXPECT_EQ(back.size(), cv::Size(7, 9));
  EXPECT_EQ(cv::norm(back, cv::Mat(9, 7, CV_8UC3, cv::Scalar(200, 100, 50)), cv::NORM_INF), 0);
  EXPECT_THROW(scalehp::encode_png(cv::Mat(2, 2, CV_8UC1)), scalehp::Error);
}
