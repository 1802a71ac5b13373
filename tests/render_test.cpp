// The pictures draw the hands where they are: skeleton pixels appear at the
// joints in the overlay, and the metric views are drawn even with no hands.
#include <gtest/gtest.h>

#include "render.h"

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

}  // namespace
