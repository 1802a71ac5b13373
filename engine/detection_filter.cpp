#include "detection_filter.h"

#include <algorithm>
#include <cmath>
#include <numeric>

#include "error.h"

namespace scalehp {

float box_iou(const BoxXYXY& a, const BoxXYXY& b) {
  const float iw = std::max(0.0f, std::min(a[2], b[2]) - std::max(a[0], b[0]));
  const float ih = std::max(0.0f, std::min(a[3], b[3]) - std::max(a[1], b[1]));
  const float inter = iw * ih;
  const float area_a = std::max(0.0f, a[2] - a[0]) * std::max(0.0f, a[3] - a[1]);
  const float area_b = std::max(0.0f, b[2] - b[0]) * std::max(0.0f, b[3] - b[1]);
  const float uni = area_a + area_b - inter;
  return uni > 0 ? inter / uni : 0.0f;
}

BoxXYXY cxcywh_to_xyxy(const std::array<float, 4>& b) {
  return {b[0] - 0.5f * b[2], b[1] - 0.5f * b[3], b[0] + 0.5f * b[2], b[1] + 0.5f * b[3]};
}

std::vector<int> filter_detections(const std::vector<float>& scores, const std::vector<BoxXYXY>& boxes,
                                   float score_threshold, float nms_iou, int max_hands) {
  if (scores.size() != boxes.size()) throw Error("filter_detections: scores and boxes differ in count");
  std::vector<int> order;
  for (int i = 0; i < int(scores.size()); ++i)
    if (std::isfinite(scores[i]) && scores[i] >= score_threshold) order.push_back(i);
  std::stable_sort(order.begin(), order.end(), [&](int a, int b) { return scores[a] > scores[b]; });
  std::vector<int> kept;
  for (int i : order) {
    if (int(kept.size()) >= max_hands) break;
    bool suppressed = false;
    for (int k : kept)
      if (box_iou(boxes[i], boxes[k]) > nms_iou) {
        suppressed = true;
        break;
      }
    if (!suppressed) kept.push_back(i);
  }
  return kept;
}

}  // namespace scalehp
