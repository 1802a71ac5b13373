#pragma once
// Pictures of a result for a person to check: the image with boxes and 2D
// skeletons, and the hands in metric camera space seen from the front, the side
// and the top, in millimetres.
#include <cstdint>
#include <opencv2/core.hpp>
#include <vector>

#include "hand_result.h"
#include "image.h"

namespace scalehp {

// BGR image the size of `image`: boxes, skeletons (one colour per finger),
// score, scale and root depth printed by each hand.
cv::Mat draw_overlay(const RgbImage& image, const std::vector<HandResult>& hands);

// BGR figure with three orthographic views of the camera frame (x right, y
// down, z forward): front (x-y), side (z-y) and top (x-z), with millimetre
// grids. Degenerate hands, and hands with a joint that is not finite or lies beyond 1e15 m,
// are left out (their metric pose is unknown).
cv::Mat draw_metric_views(const std::vector<HandResult>& hands);

// A BGR picture (CV_8UC3) as a PNG file's bytes, written with libpng as OpenCV's
// writer does by default (the Sub filter, zlib's fastest level, run-length
// strategy). Throws Error where libpng fails (out of memory).
std::vector<uint8_t> encode_png(const cv::Mat& bgr);

}  // namespace scalehp
