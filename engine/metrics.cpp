// FreiHAND-protocol metrics (see metrics.h and docs/SOLVER.md).
#include "metrics.h"

#include <Eigen/SVD>
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <tuple>

#include "error.h"
#include "number_text.h"

namespace scalehp {

double imr_scale(const Joints3d& joints) {
  double sum = 0;
  for (const auto& bone : kImrBones) sum += (joints.row(bone[1]) - joints.row(bone[0])).norm();
  return sum / double(kImrBones.size());
}

Joints2d project(const Intrinsics<double>& K, const Joints3d& joints_cam) {
  Joints2d uv;
  for (int j = 0; j < kNumJoints; ++j) {
    const double z = joints_cam(j, 2);
    uv(j, 0) = K.fx * joints_cam(j, 0) / z + K.cx;
    uv(j, 1) = K.fy * joints_cam(j, 1) / z + K.cy;
  }
  return uv;
}

Joints3d procrustes_align(const Joints3d& gt, const Joints3d& pred) {
  const Eigen::RowVector3d mean_gt = gt.colwise().mean();
  const Eigen::RowVector3d mean_pred = pred.colwise().mean();
  Joints3d a = gt.rowwise() - mean_gt;
  Joints3d b = pred.rowwise() - mean_pred;
  const double norm_gt = a.norm() + 1e-8;  // Frobenius norms, +1e-8 as eval.py
  const double norm_pred = b.norm() + 1e-8;
  a /= norm_gt;
  b /= norm_pred;
  // scipy.linalg.orthogonal_procrustes(a, b): R = U V^T with U S V^T = a^T b,
  // scale = sum(S); R may be a reflection (eval.py does not fix it).
  const Eigen::Matrix3d m = a.transpose().lazyProduct(b);  // small: no blocked GEMM
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(m, Eigen::ComputeFullU | Eigen::ComputeFullV);
  const Eigen::Matrix3d R = svd.matrixU() * svd.matrixV().transpose();
  const double scale = svd.singularValues().sum();
  Joints3d aligned = (b * R.transpose()) * (scale * norm_gt);
  aligned.rowwise() += mean_gt;
  return aligned;
}

PoseErrors pose_errors(const Joints3d& gt, const Joints3d& pred) {
  PoseErrors e;
  e.dist_cs = (pred - gt).rowwise().norm().array();
  const Joints3d gt_r = gt.rowwise() - gt.row(0);
  const Joints3d pred_r = pred.rowwise() - pred.row(0);
  e.dist_r = (pred_r - gt_r).rowwise().norm().array();
  e.dist_pa = (procrustes_align(gt, pred) - gt).rowwise().norm().array();
  e.cs_mpjpe = e.dist_cs.mean();
  e.r_mpjpe = e.dist_r.mean();
  e.pa_mpjpe = e.dist_pa.mean();
  const Eigen::RowVector3d droot = pred.row(0) - gt.row(0);
  e.root_l2 = droot.norm();
  for (int k = 0; k < 3; ++k) e.root_abs[k] = std::abs(droot(k));
  return e;
}

double box_iou(const Box& a, const Box& b) {
  const double iw = std::min(a[2], b[2]) - std::max(a[0], b[0]);
  const double ih = std::min(a[3], b[3]) - std::max(a[1], b[1]);
  const double inter = std::max(0.0, iw) * std::max(0.0, ih);
  const double area_a = std::max(0.0, a[2] - a[0]) * std::max(0.0, a[3] - a[1]);
  const double area_b = std::max(0.0, b[2] - b[0]) * std::max(0.0, b[3] - b[1]);
  const double uni = area_a + area_b - inter;
  return uni > 0 ? inter / uni : 0.0;
}

bool box_outside_image(const Box& b, int width, int height) {
  return !(b[0] < width - 0.5 && b[2] > -0.5 && b[1] < height - 0.5 && b[3] > -0.5);
}

std::vector<double> pck_thresholds() {
  // numpy.linspace: start + k * (range / (n - 1)), last value exactly the end.
  std::vector<double> t(kPckSteps);
  const double step = kPckMax / double(kPckSteps - 1);
  for (int k = 0; k < kPckSteps; ++k) t[k] = double(k) * step;
  t.back() = kPckMax;
  return t;
}

namespace {

void require_finite(const Joints3d& j, const char* what) {
  if (!j.allFinite()) throw InputError(std::string(what) + " joints are not all finite");
}

void count_below(const Eigen::Array<double, kNumJoints, 1>& dist, const std::vector<double>& thresholds,
                 std::vector<std::size_t>& below) {
  for (std::size_t k = 0; k < thresholds.size(); ++k)
    below[k] += std::size_t((dist <= thresholds[k]).count());
}

// FreiHAND's AUC: trapezoid integral of the PCK curve over the thresholds,
// divided by the integral of 1 over the same thresholds.
double auc(const std::vector<double>& pck, const std::vector<double>& t) {
  double area = 0, norm = 0;
  for (std::size_t k = 1; k < t.size(); ++k) {
    area += 0.5 * (pck[k] + pck[k - 1]) * (t[k] - t[k - 1]);
    norm += t[k] - t[k - 1];
  }
  return area / norm;
}

std::vector<double> curve(const std::vector<std::size_t>& below, std::size_t count) {
  std::vector<double> pck(below.size(), 0.0);
  if (count == 0) return pck;
  for (std::size_t k = 0; k < below.size(); ++k) pck[k] = double(below[k]) / double(count * kNumJoints);
  return pck;
}

}  // namespace

void MetricAccumulator::add_pose(const Joints3d& gt, const Joints3d& pred) {
  require_finite(gt, "ground-truth");
  require_finite(pred, "predicted");
  const PoseErrors e = pose_errors(gt, pred);
  if (!std::isfinite(e.cs_mpjpe) || !std::isfinite(e.r_mpjpe) || !std::isfinite(e.pa_mpjpe))
    throw InputError("joint coordinates too large to evaluate (errors overflow)");
  ++count_;
  cs_ += e.cs_mpjpe;
  r_ += e.r_mpjpe;
  pa_ += e.pa_mpjpe;
  root_l2_ += e.root_l2;
  for (int k = 0; k < 3; ++k) root_abs_[k] += e.root_abs[k];
  count_below(e.dist_cs, thresholds_, below_cs_);
  count_below(e.dist_r, thresholds_, below_r_);
  count_below(e.dist_pa, thresholds_, below_pa_);
}

void MetricAccumulator::add_scale(double gt_scale, double pred_scale) {
  if (!std::isfinite(gt_scale) || !std::isfinite(pred_scale)) throw InputError("scale is not finite");
  ++scale_count_;
  scale_l1_ += std::abs(pred_scale - gt_scale);
}

void MetricAccumulator::add_projection(const Intrinsics<double>& K, const Joints3d& gt, const Joints3d& pred) {
  check_intrinsics(K);
  require_finite(gt, "ground-truth");
  require_finite(pred, "predicted");
  if ((pred.col(2).array() <= 0).any()) {
    ++skipped_2d_;
    return;
  }
  add_2d(K, gt, project(K, pred));
}

void MetricAccumulator::add_2d(const Intrinsics<double>& K, const Joints3d& gt, const Joints2d& pred_2d) {
  check_intrinsics(K);
  require_finite(gt, "ground-truth");
  if (!pred_2d.allFinite()) throw InputError("predicted 2D joints are not all finite");
  if ((gt.col(2).array() <= 0).any()) {
    ++skipped_2d_;
    return;
  }
  const double err = (pred_2d - project(K, gt)).rowwise().norm().mean();
  if (!std::isfinite(err))
    throw InputError("2D error overflows (joints too large or too close to z = 0, or K too large)");
  ++count_2d_;
  err_2d_ += err;
}

void MetricAccumulator::add_detections(const std::vector<Box>& gt, const std::vector<Box>& pred) {
  std::vector<std::tuple<double, std::size_t, std::size_t>> pairs;
  for (std::size_t g = 0; g < gt.size(); ++g)
    for (std::size_t p = 0; p < pred.size(); ++p) {
      const double iou = box_iou(gt[g], pred[p]);
      if (iou >= 0.5) pairs.emplace_back(iou, g, p);
    }
  std::stable_sort(pairs.begin(), pairs.end(),
                   [](const auto& x, const auto& y) { return std::get<0>(x) > std::get<0>(y); });
  std::vector<bool> gt_used(gt.size(), false), pred_used(pred.size(), false);
  for (const auto& [iou, g, p] : pairs) {
    if (gt_used[g] || pred_used[p]) continue;
    gt_used[g] = pred_used[p] = true;
    ++matched_boxes_;
  }
  gt_boxes_ += gt.size();
}

MetricSummary MetricAccumulator::summary() const {
  MetricSummary s;
  s.count = count_;
  s.pck_thresholds = thresholds_;
  s.pck_cs = curve(below_cs_, count_);
  s.pck_r = curve(below_r_, count_);
  s.pck_pa = curve(below_pa_, count_);
  if (count_) {
    const double n = double(count_);
    s.cs_mpjpe = cs_ / n;
    s.r_mpjpe = r_ / n;
    s.pa_mpjpe = pa_ / n;
    s.root_l2 = root_l2_ / n;
    for (int k = 0; k < 3; ++k) s.root_abs[k] = root_abs_[k] / n;
    s.auc_cs = auc(s.pck_cs, thresholds_);
    s.auc_r = auc(s.pck_r, thresholds_);
    s.auc_pa = auc(s.pck_pa, thresholds_);
  }
  s.scale_count = scale_count_;
  if (scale_count_) s.scale_l1 = scale_l1_ / double(scale_count_);
  s.count_2d = count_2d_;
  s.skipped_2d = skipped_2d_;
  if (count_2d_) s.err_2d_px = err_2d_ / double(count_2d_);
  s.gt_boxes = gt_boxes_;
  s.matched_boxes = matched_boxes_;
  if (gt_boxes_) s.detection_recall = double(matched_boxes_) / double(gt_boxes_);
  return s;
}

nlohmann::json summary_json(const MetricSummary& s) {
  nlohmann::json j;
  j["count"] = s.count;
  // Without a sample the errors, their AUCs and PCK curves are undefined: null, not 0.
  auto pose = [&](const auto& v) { return s.count ? nlohmann::json(v) : nlohmann::json(nullptr); };
  j["cs_mpjpe_mm"] = pose(s.cs_mpjpe * 1e3);
  j["r_mpjpe_mm"] = pose(s.r_mpjpe * 1e3);
  j["pa_mpjpe_mm"] = pose(s.pa_mpjpe * 1e3);
  j["root_l2_mm"] = pose(s.root_l2 * 1e3);
  j["root_abs_x_mm"] = pose(s.root_abs[0] * 1e3);
  j["root_abs_y_mm"] = pose(s.root_abs[1] * 1e3);
  j["root_abs_z_mm"] = pose(s.root_abs[2] * 1e3);
  j["auc_0_50mm"] = pose(s.auc_cs);
  j["r_auc_0_50mm"] = pose(s.auc_r);
  j["pa_auc_0_50mm"] = pose(s.auc_pa);
  std::vector<double> t_mm(s.pck_thresholds.size());
  for (std::size_t k = 0; k < t_mm.size(); ++k) t_mm[k] = s.pck_thresholds[k] * 1e3;
  j["pck_thresholds_mm"] = t_mm;
  j["pck_cs"] = pose(s.pck_cs);
  j["pck_r"] = pose(s.pck_r);
  j["pck_pa"] = pose(s.pck_pa);
  j["scale_count"] = s.scale_count;
  j["scale_l1_mm"] = s.scale_count ? nlohmann::json(s.scale_l1 * 1e3) : nlohmann::json(nullptr);
  j["count_2d"] = s.count_2d;
  j["skipped_2d"] = s.skipped_2d;
  if (s.count_2d) j["err_2d_px"] = s.err_2d_px;
  j["gt_boxes"] = s.gt_boxes;
  if (s.gt_boxes) j["detection_recall_iou50"] = s.detection_recall;
  return j;
}

std::string summary_table(const MetricSummary& s) {
  std::string out = "FreiHAND-protocol evaluation, " + std::to_string(s.count) + " samples\n";
  // "  NAME (left-aligned in 26) VALUE (right-aligned in 10, 3 decimals)"
  auto start = [&](const std::string& name, const std::string& value) {
    out += "  " + pad_right(name, 26) + " " + pad_left(value, 10);
  };
  // A pose row without a sample is undefined: n/a, not 0.
  auto row = [&](const char* name, double value, const char* unit, bool defined) {
    start(name, defined ? format_fixed(value, 3) : "n/a");
    out += defined && *unit ? std::string(" ") + unit + "\n" : "\n";
  };
  const bool any = s.count > 0;
  row("CS-MPJPE", s.cs_mpjpe * 1e3, "mm", any);
  row("R-MPJPE", s.r_mpjpe * 1e3, "mm", any);
  row("PA-MPJPE", s.pa_mpjpe * 1e3, "mm", any);
  row("root L2", s.root_l2 * 1e3, "mm", any);
  row("root |dX|", s.root_abs[0] * 1e3, "mm", any);
  row("root |dY|", s.root_abs[1] * 1e3, "mm", any);
  row("root |dZ|", s.root_abs[2] * 1e3, "mm", any);
  row("AUC 0-50 mm (CS)", s.auc_cs, "", any);
  row("AUC 0-50 mm (R)", s.auc_r, "", any);
  row("AUC 0-50 mm (PA)", s.auc_pa, "", any);
  row("scale L1", s.scale_l1 * 1e3, "mm", s.scale_count > 0);
  if (s.count_2d) {
    start("2D error", format_fixed(s.err_2d_px, 3));
    out += " px (" + std::to_string(s.count_2d) + " samples, " + std::to_string(s.skipped_2d) +
           " skipped: z <= 0)\n";
  }
  if (s.gt_boxes) {
    start("detection recall @IoU0.5", format_fixed(s.detection_recall, 3));
    out += " (" + std::to_string(s.matched_boxes) + " of " + std::to_string(s.gt_boxes) + " boxes)\n";
  }
  return out;
}

}  // namespace scalehp
