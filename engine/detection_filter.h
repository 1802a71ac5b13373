#pragma once
// The detector's last, tiny step on the CPU (SPEC §3 "Filter"): keep queries
// whose score reaches the threshold, suppress overlaps greedily by IoU, keep at
// most `max_hands`.
#include <array>
#include <vector>

namespace scalehp {

using BoxXYXY = std::array<float, 4>;  // x0, y0, x1, y1

float box_iou(const BoxXYXY& a, const BoxXYXY& b);
BoxXYXY cxcywh_to_xyxy(const std::array<float, 4>& b);

// Indices of the kept queries, best score first. Equal scores keep the lower
// query index first, so the result is the same on every backend.
std::vector<int> filter_detections(const std::vector<float>& scores, const std::vector<BoxXYXY>& boxes,
                                   float score_threshold, float nms_iou, int max_hands);

}  // namespace scalehp
