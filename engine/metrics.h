#pragma once
// The FreiHAND evaluation protocol (SPEC §7, lmb-freiburg/freihand eval.py) and
// the helpers it needs: the IMR scale s*, projection, the similarity Procrustes
// alignment, per-sample pose errors and an accumulator that every evaluation
// mode (prediction files, or a model run over a dataset) feeds. All lengths are
// metres inside; the summary reports millimetres where the key says so.
#include <array>
#include <cstddef>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "solver.h"

namespace scalehp {

using Joints3d = Joints3<double>;
using Joints2d = Joints2<double>;

// The 12 bones of the index, middle and ring fingers (SPEC §6).
constexpr std::array<std::array<int, 2>, 12> kImrBones = {{{0, 5}, {5, 6}, {6, 7}, {7, 8},
                                                           {0, 9}, {9, 10}, {10, 11}, {11, 12},
                                                           {0, 13}, {13, 14}, {14, 15}, {15, 16}}};

// s* = mean length of the 12 IMR bones.
double imr_scale(const Joints3d& joints);

// No hand's IMR bones average more than this many metres (a person's, about 0.03): joints beyond
// it are in another unit, most often millimetres.
constexpr double kMaxHandScale = 1.0;
// Nor less than this (a millimetre): such joints all but coincide, and the ground truth's
// unit-scale joints, and Procrustes against them, divide by it.
constexpr double kMinHandScale = 1e-3;

// u = fx*x/z + cx, v = fy*y/z + cy. Joints with z <= 0 have no image; the caller checks.
Joints2d project(const Intrinsics<double>& K, const Joints3d& joints_cam);

// FreiHAND's align_w_scale: centre both on their means, divide each by its
// Frobenius norm (+1e-8, as eval.py), R = U V^T from the SVD U S V^T of
// gt^T * pred, scale = sum of singular values, no reflection fix; the
// prediction is mapped back with the ground truth's norm and mean.
Joints3d procrustes_align(const Joints3d& gt, const Joints3d& pred);

// Errors of one sample (metres). dist_* are the 21 per-joint distances.
struct PoseErrors {
  Eigen::Array<double, kNumJoints, 1> dist_cs, dist_r, dist_pa;
  double cs_mpjpe = 0, r_mpjpe = 0, pa_mpjpe = 0;
  double root_l2 = 0;
  std::array<double, 3> root_abs{};  // |dX|, |dY|, |dZ| of the root joint
};
PoseErrors pose_errors(const Joints3d& gt, const Joints3d& pred);

// Axis-aligned box x0, y0, x1, y1 (pixels).
using Box = std::array<double, 4>;
double box_iou(const Box& a, const Box& b);
// Whether the box lies wholly outside a width×height image, whose pixels' edges run from
// -0.5 to width - 0.5 (SPEC §2): no detector can find such a hand, and no query overlaps it.
bool box_outside_image(const Box& b, int width, int height);

// PCK thresholds as FreiHAND's get_measures(0.0, 0.05, 100): numpy's
// linspace(0, 0.05, 100) in metres; a joint is correct when its error <= t.
constexpr int kPckSteps = 100;
constexpr double kPckMax = 0.05;
std::vector<double> pck_thresholds();

struct MetricSummary {
  std::size_t count = 0;  // samples with a 3D pose
  double cs_mpjpe = 0, r_mpjpe = 0, pa_mpjpe = 0, root_l2 = 0;
  std::array<double, 3> root_abs{};
  std::vector<double> pck_thresholds;             // metres
  std::vector<double> pck_cs, pck_r, pck_pa;      // fraction of joints within each threshold
  double auc_cs = 0, auc_r = 0, auc_pa = 0;       // trapezoid area / threshold range
  std::size_t scale_count = 0;
  double scale_l1 = 0;                            // |s_pred - s_gt| (metres)
  std::size_t count_2d = 0, skipped_2d = 0;       // samples with / without a valid projection
  double err_2d_px = 0;
  std::size_t gt_boxes = 0, matched_boxes = 0;
  double detection_recall = 0;                    // at IoU >= 0.5
};

class MetricAccumulator {
 public:
  // One sample's metric joints. Throws InputError on non-finite joints.
  void add_pose(const Joints3d& gt, const Joints3d& pred);
  // Scale L1 of one sample (metres), e.g. the decoder's s against s* of the ground truth.
  void add_scale(double gt_scale, double pred_scale);
  // Mean 2D joint error in pixels of the two poses projected with K; a sample
  // where either pose has a joint at z <= 0 is counted in skipped_2d instead.
  void add_projection(const Intrinsics<double>& K, const Joints3d& gt, const Joints3d& pred);
  // 2D error of predicted pixels against the ground truth projected with K.
  void add_2d(const Intrinsics<double>& K, const Joints3d& gt, const Joints2d& pred_2d);
  // One image's boxes: each ground-truth box is matched to at most one
  // prediction (greedy by IoU, highest first) and recalled when IoU >= 0.5.
  void add_detections(const std::vector<Box>& gt, const std::vector<Box>& pred);

  MetricSummary summary() const;

 private:
  std::size_t count_ = 0;
  double cs_ = 0, r_ = 0, pa_ = 0, root_l2_ = 0;
  std::array<double, 3> root_abs_{};
  std::vector<double> thresholds_ = pck_thresholds();
  std::vector<std::size_t> below_cs_ = std::vector<std::size_t>(kPckSteps, 0);
  std::vector<std::size_t> below_r_ = std::vector<std::size_t>(kPckSteps, 0);
  std::vector<std::size_t> below_pa_ = std::vector<std::size_t>(kPckSteps, 0);
  std::size_t scale_count_ = 0;
  double scale_l1_ = 0;
  std::size_t count_2d_ = 0, skipped_2d_ = 0;
  double err_2d_ = 0;
  std::size_t gt_boxes_ = 0, matched_boxes_ = 0;
};

// The summary as JSON (keys in mm where they say so; count, pck curves, ...)
// and as a readable table. Shared by every evaluation mode.
nlohmann::json summary_json(const MetricSummary& s);
std::string summary_table(const MetricSummary& s);

}  // namespace scalehp
