#include <gtest/gtest.h>

#include <cmath>

#include "detection_filter.h"

using scalehp::BoxXYXY;
using scalehp::filter_detections;

TEST(DetectionFilter, IouOfKnownBoxes) {
  EXPECT_FLOAT_EQ(scalehp::box_iou({0, 0, 2, 2}, {1, 1, 3, 3}), 1.0f / 7.0f);
  EXPECT_FLOAT_EQ(scalehp::box_iou({0, 0, 1, 1}, {2, 2, 3, 3}), 0.0f);
  EXPECT_FLOAT_EQ(scalehp::box_iou({0, 0, 1, 1}, {0, 0, 1, 1}), 1.0f);
  EXPECT_FLOAT_EQ(scalehp::box_iou({0, 0, 0, 0}, {0, 0, 0, 0}), 0.0f);  // degenerate: no NaN
  const BoxXYXY b = scalehp::cxcywh_to_xyxy({0.5f, 0.4f, 0.2f, 0.6f});
  EXPECT_FLOAT_EQ(b[0], 0.4f);
  EXPECT_FLOAT_EQ(b[3], 0.7f);
}

TEST(DetectionFilter, ThresholdNmsAndCap) {
  // 0 and 1 overlap heavily (IoU 0.81), 2 is apart, 3 is below threshold, 4 is a NaN score.
  const std::vector<BoxXYXY> boxes = {{0, 0, 10, 10}, {0, 0, 9, 9}, {20, 20, 30, 30}, {40, 40, 50, 50}, {60, 0, 70, 9}};
  const std::vector<float> scores = {0.8f, 0.9f, 0.5f, 0.2f, std::nanf("")};
  EXPECT_EQ(filter_detections(scores, boxes, 0.3f, 0.5f, 10), std::vector<int>({1, 2}));
  EXPECT_EQ(filter_detections(scores, boxes, 0.3f, 0.9f, 10), std::vector<int>({1, 0, 2}));
  EXPECT_EQ(filter_detections(scores, boxes, 0.3f, 0.9f, 2), std::vector<int>({1, 0}));
  EXPECT_TRUE(filter_detections(scores, boxes, 0.95f, 0.5f, 10).empty());
  // Equal scores: the lower query index wins.
  EXPECT_EQ(filter_detections({0.7f, 0.7f}, {{0, 0, 1, 1}, {0, 0, 1, 1}}, 0.1f, 0.5f, 5), std::vector<int>({0}));
}
