// FreiHAND-protocol metrics (engine/metrics.h) against cases computed by hand
// and against an independent closed form of the similarity Procrustes.
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <random>

#include <Eigen/Eigenvalues>

#include "error.h"
#include "hand_fixtures.h"
#include "metrics.h"

namespace scalehp {
namespace {

Joints3d random_hand_m(std::mt19937& rng) {
  const testing::HandScene h = testing::random_scene(rng);
  return h.joints_cam();
}

// Similarity Procrustes without an SVD: for M = a^T b (a, b centred and
// normalised), U V^T is the orthogonal polar factor of M, M (M^T M)^(-1/2),
// and the sum of singular values is trace((M^T M)^(1/2)). Reflections allowed.
Joints3d procrustes_by_polar(const Joints3d& gt, const Joints3d& pred) {
  const Eigen::RowVector3d mg = gt.colwise().mean(), mp = pred.colwise().mean();
  Joints3d a = gt.rowwise() - mg, b = pred.rowwise() - mp;
  const double na = a.norm() + 1e-8, nb = b.norm() + 1e-8;
  a /= na;
  b /= nb;
  const Eigen::Matrix3d M = a.transpose().lazyProduct(b);
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es(M.transpose() * M);
  const Eigen::Matrix3d R = M * es.operatorInverseSqrt();
  const double scale = es.operatorSqrt().trace();
  Joints3d out = b * R.transpose() * scale * na;
  out.rowwise() += mg;
  return out;
}

TEST(Metrics, ImrScaleIsTheMeanOfTheTwelveBones) {
  // Joints along x: bone (a, b) has length |b - a| * 0.01, so the 12 IMR bones
  // (0,5),(5,6),(6,7),(7,8) = 5,1,1,1; (0,9),... = 9,1,1,1; (0,13),... = 13,1,1,1 (cm).
  Joints3d j = Joints3d::Zero();
  for (int k = 0; k < kNumJoints; ++k) j(k, 0) = 0.01 * k;
  EXPECT_NEAR(imr_scale(j), 0.01 * (5 + 9 + 13 + 9) / 12.0, 1e-15);
  // Invariant to rigid motion, linear in size.
  std::mt19937 rng(21);
  const Joints3d h = random_hand_m(rng);
  const Eigen::Matrix3d R = testing::random_rotation(rng);
  Joints3d moved = (h * R.transpose() * 2.5).rowwise() + Eigen::RowVector3d(0.1, -0.2, 0.7);
  EXPECT_NEAR(imr_scale(moved), 2.5 * imr_scale(h), 1e-12);
}

TEST(Metrics, ProjectIsThePinholeModel) {
  Joints3d j = Joints3d::Constant(1.0);
  j.row(4) << 0.1, -0.05, 0.5;
  const Joints2d uv = project({1000.0, 900.0, 320.0, 240.0}, j);
  EXPECT_DOUBLE_EQ(uv(4, 0), 1000.0 * 0.2 + 320.0);
  EXPECT_DOUBLE_EQ(uv(4, 1), 900.0 * -0.1 + 240.0);
  EXPECT_DOUBLE_EQ(uv(0, 0), 1320.0);
}

// eval.py adds 1e-8 (metres) to both Frobenius norms, so an exact similarity
// aligns to gt_c * (1 - O(1e-8 / |gt_c|)): every joint is off by at most about
// 3e-8 m. Below 5e-8 m = 5e-5 mm counts as zero.
constexpr double kEpsBound = 5e-8;

TEST(Metrics, ExactSimilarityTransformHasZeroPaMpjpe) {
  std::mt19937 rng(22);
  for (int trial = 0; trial < 50; ++trial) {
    const Joints3d gt = random_hand_m(rng);
    const Eigen::Matrix3d R = testing::random_rotation(rng);
    const double c = std::uniform_real_distribution<double>(0.5, 2.0)(rng);
    const Joints3d pred = (gt * R.transpose() * c).rowwise() + Eigen::RowVector3d(0.03, -0.1, 0.25);
    const PoseErrors e = pose_errors(gt, pred);
    EXPECT_LT(e.pa_mpjpe, kEpsBound) << "trial " << trial;
    EXPECT_GT(e.cs_mpjpe, 1e-3);
  }
}

TEST(Metrics, PureTranslationHasZeroRootRelativeError) {
  std::mt19937 rng(23);
  const Joints3d gt = random_hand_m(rng);
  const Eigen::RowVector3d t(0.003, -0.004, 0.012);  // |t| = 13 mm
  const PoseErrors e = pose_errors(gt, gt.rowwise() + t);
  EXPECT_LT(e.r_mpjpe, 1e-15);
  EXPECT_LT(e.pa_mpjpe, kEpsBound);
  EXPECT_NEAR(e.cs_mpjpe, 0.013, 1e-15);
  EXPECT_NEAR(e.root_l2, 0.013, 1e-15);
  EXPECT_NEAR(e.root_abs[0], 0.003, 1e-15);
  EXPECT_NEAR(e.root_abs[1], 0.004, 1e-15);
  EXPECT_NEAR(e.root_abs[2], 0.012, 1e-15);
}

TEST(Metrics, ProcrustesMatchesAnIndependentClosedForm) {
  std::mt19937 rng(24);
  std::normal_distribution<double> noise(0.0, 0.01);
  for (int trial = 0; trial < 50; ++trial) {
    const Joints3d gt = random_hand_m(rng);
    Joints3d pred = (gt * testing::random_rotation(rng).transpose() * 1.3).rowwise() + Eigen::RowVector3d(0.1, 0, 0);
    for (int j = 0; j < kNumJoints; ++j) pred.row(j) += Eigen::RowVector3d(noise(rng), noise(rng), noise(rng));
    const Joints3d a = procrustes_align(gt, pred), b = procrustes_by_polar(gt, pred);
    EXPECT_LT((a - b).cwiseAbs().maxCoeff(), 1e-12) << "trial " << trial;
    // Optimal similarity: no perturbation of the result fits better.
    const double best = (a - gt).squaredNorm();
    EXPECT_LT(best, ((a * 1.001).rowwise() - a.colwise().mean() * 0.001 - gt).squaredNorm());
    EXPECT_LT(best, (a.rowwise() + Eigen::RowVector3d(1e-4, 0, 0) - gt).squaredNorm());
  }
}

TEST(Metrics, KnownRotationAndScale) {
  // A 90-degree turn about z, scale 2, shift: x' = -2y, y' = 2x, z' = 2z + 1.
  std::mt19937 rng(25);
  const Joints3d gt = random_hand_m(rng);
  Joints3d pred(gt.rows(), 3);
  pred.col(0) = -2.0 * gt.col(1);
  pred.col(1) = 2.0 * gt.col(0);
  pred.col(2) = (2.0 * gt.col(2)).array() + 1.0;
  EXPECT_LT(pose_errors(gt, pred).pa_mpjpe, kEpsBound);
  // Root-relative error of a scale-2 copy is |J - J0| on average.
  const Joints3d rel = gt.rowwise() - gt.row(0);
  EXPECT_NEAR(pose_errors(gt, (gt * 2.0).eval()).r_mpjpe, rel.rowwise().norm().mean(), 1e-15);
}

TEST(Metrics, ReflectionIsNotFixedAsInFreihand) {
  // eval.py takes R = U V^T without the det(R) = +1 correction, so a mirrored
  // prediction aligns perfectly (a reflection is an orthogonal R).
  std::mt19937 rng(26);
  const Joints3d gt = random_hand_m(rng);
  Joints3d mirrored = gt;
  mirrored.col(0) = -gt.col(0);
  EXPECT_LT(pose_errors(gt, mirrored).pa_mpjpe, kEpsBound);
  EXPECT_GT(pose_errors(gt, mirrored).r_mpjpe, 1e-3);
  // A rotation-only fit (det +1) could not do that for a non-planar hand.
  const Eigen::RowVector3d mg = gt.colwise().mean(), mp = mirrored.colwise().mean();
  const Eigen::Matrix3d M = (gt.rowwise() - mg).transpose().lazyProduct(mirrored.rowwise() - mp);
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(M, Eigen::ComputeFullU | Eigen::ComputeFullV);
  EXPECT_LT((svd.matrixU() * svd.matrixV().transpose()).determinant(), 0.0);
}

TEST(Metrics, PckAndAucFollowFreihandsCurve) {
  const std::vector<double> t = pck_thresholds();
  ASSERT_EQ(t.size(), 100u);
  EXPECT_EQ(t.front(), 0.0);
  EXPECT_EQ(t.back(), 0.05);
  EXPECT_DOUBLE_EQ(t[1], 0.05 / 99);
  // Every joint 10 mm off: PCK is 0 up to t19 = 9.596 mm and 1 from t20 = 10.101 mm.
  // Trapezoid area = 0.5 * step + (0.05 - t20) = 0.05 - 19.5 * step; AUC = 1 - 19.5 / 99.
  std::mt19937 rng(27);
  const Joints3d gt = random_hand_m(rng);
  MetricAccumulator acc;
  acc.add_pose(gt, gt.rowwise() + Eigen::RowVector3d(0.0, 0.01, 0.0));
  const MetricSummary s = acc.summary();
  EXPECT_EQ(s.pck_cs[19], 0.0);
  EXPECT_EQ(s.pck_cs[20], 1.0);
  EXPECT_NEAR(s.auc_cs, 1.0 - 19.5 / 99.0, 1e-12);
  // Root-aligned and Procrustes-aligned: errors of rounding size only, so PCK
  // is 1 from the first positive threshold on (at t = 0 only exact zeros count).
  for (int k = 1; k < kPckSteps; ++k) ASSERT_EQ(s.pck_r[k], 1.0) << k;
  for (int k = 1; k < kPckSteps; ++k) ASSERT_EQ(s.pck_pa[k], 1.0) << k;
  EXPECT_GE(s.auc_r, 1.0 - 0.5 / 99.0 - 1e-12);
  EXPECT_GE(s.auc_pa, 1.0 - 0.5 / 99.0 - 1e-12);
  // Half the joints at 0, half beyond 50 mm (in two samples): AUC 0.5 exactly
  // when the zero-error joints count at t = 0 too (error <= t).
  MetricAccumulator half;
  half.add_pose(gt, gt);
  half.add_pose(gt, gt.rowwise() + Eigen::RowVector3d(0.1, 0.0, 0.0));
  EXPECT_NEAR(half.summary().auc_cs, 0.5, 1e-12);
  EXPECT_EQ(half.summary().pck_cs[0], 0.5);
}

TEST(Metrics, MeanOverJointsThenOverSamples) {
  std::mt19937 rng(28);
  const Joints3d gt = random_hand_m(rng);
  Joints3d one_off = gt;
  one_off.row(5) += Eigen::RowVector3d(0.021, 0, 0);  // sample 1: 21 mm on one joint -> 1 mm
  MetricAccumulator acc;
  acc.add_pose(gt, one_off);
  acc.add_pose(gt, gt.rowwise() + Eigen::RowVector3d(0, 0, 0.005));  // sample 2: 5 mm everywhere
  const MetricSummary s = acc.summary();
  EXPECT_EQ(s.count, 2u);
  EXPECT_NEAR(s.cs_mpjpe, (0.001 + 0.005) / 2, 1e-15);
  EXPECT_NEAR(s.root_l2, 0.0025, 1e-15);
  EXPECT_NEAR(s.root_abs[2], 0.0025, 1e-15);
  EXPECT_NEAR(s.root_abs[0], 0.0, 1e-15);
  EXPECT_NEAR(s.r_mpjpe, 0.0005, 1e-15);
}

TEST(Metrics, ScaleTwoDAndDetection) {
  std::mt19937 rng(29);
  const testing::HandScene h = testing::random_scene(rng);
  const Joints3d gt = h.joints_cam();
  MetricAccumulator acc;
  acc.add_scale(0.040, 0.043);
  acc.add_scale(0.050, 0.049);
  // 2D: predicted pixels off by (3, 4) px everywhere -> 5 px.
  acc.add_2d(h.K, gt, (project(h.K, gt).rowwise() + Eigen::RowVector2d(3.0, -4.0)).eval());
  // Projection of a 3D prediction: the same pose pushed along the rays projects identically.
  acc.add_projection(h.K, gt, (gt * 1.7).eval());
  Joints3d behind = gt;
  behind(4, 2) = -0.1;
  acc.add_projection(h.K, gt, behind);  // no image: skipped, not averaged
  // Boxes: IoU([0,0,2,2], [1,1,3,3]) = 1/7; two ground-truth boxes near one
  // prediction recall one; a perfect match recalls the other image's box.
  EXPECT_NEAR(box_iou({0, 0, 2, 2}, {1, 1, 3, 3}), 1.0 / 7.0, 1e-15);
  EXPECT_EQ(box_iou({0, 0, 1, 1}, {2, 2, 3, 3}), 0.0);
  acc.add_detections({{0, 0, 10, 10}, {1, 0, 11, 10}}, {{0.5, 0, 10.5, 10}});
  acc.add_detections({{5, 5, 9, 9}}, {{5, 5, 9, 9}, {0, 0, 1, 1}});
  acc.add_detections({{5, 5, 9, 9}}, {{7, 7, 11, 11}});  // IoU 4/28 < 0.5
  const MetricSummary s = acc.summary();
  EXPECT_EQ(s.scale_count, 2u);
  EXPECT_NEAR(s.scale_l1, 0.002, 1e-15);
  EXPECT_EQ(s.count_2d, 2u);
  EXPECT_EQ(s.skipped_2d, 1u);
  EXPECT_NEAR(s.err_2d_px, 2.5, 1e-9);
  EXPECT_EQ(s.gt_boxes, 4u);
  EXPECT_EQ(s.matched_boxes, 2u);
  EXPECT_DOUBLE_EQ(s.detection_recall, 0.5);
}

TEST(Metrics, NonFiniteJointsAreAnInputError) {
  std::mt19937 rng(30);
  const Joints3d gt = random_hand_m(rng);
  Joints3d bad = gt;
  bad(3, 1) = std::numeric_limits<double>::quiet_NaN();
  MetricAccumulator acc;
  EXPECT_THROW(acc.add_pose(gt, bad), InputError);
  EXPECT_THROW(acc.add_pose(bad, gt), InputError);
  EXPECT_THROW(acc.add_scale(0.04, std::numeric_limits<double>::infinity()), InputError);
  EXPECT_THROW(acc.add_projection({-1.0, 500, 320, 240}, gt, gt), InputError);
  EXPECT_THROW(acc.add_pose(gt, (gt * 1e300).eval()), InputError);  // finite, but errors overflow
  EXPECT_EQ(acc.summary().count, 0u);
}

TEST(Metrics, SummaryJsonHasTheDocumentedKeys) {
  std::mt19937 rng(31);
  const Joints3d gt = random_hand_m(rng);
  MetricAccumulator acc;
  acc.add_pose(gt, gt.rowwise() + Eigen::RowVector3d(0.001, 0.002, -0.002));
  const nlohmann::json j = summary_json(acc.summary());
  for (const char* key : {"cs_mpjpe_mm", "r_mpjpe_mm", "pa_mpjpe_mm", "root_l2_mm", "root_abs_x_mm", "root_abs_y_mm",
                          "root_abs_z_mm", "auc_0_50mm", "count"})
    EXPECT_TRUE(j.contains(key)) << key;
  EXPECT_NEAR(j["cs_mpjpe_mm"].get<double>(), 3.0, 1e-12);
  EXPECT_NEAR(j["root_abs_y_mm"].get<double>(), 2.0, 1e-12);
  EXPECT_EQ(j["count"], 1);
  EXPECT_NE(summary_table(acc.summary()).find("CS-MPJPE"), std::string::npos);
  // Without a sample the errors, AUCs and curves are undefined: null and n/a, not 0.
  const MetricSummary none = MetricAccumulator().summary();
  const nlohmann::json e = summary_json(none);
  for (const char* key :
       {"cs_mpjpe_mm", "r_mpjpe_mm", "pa_mpjpe_mm", "root_l2_mm", "root_abs_z_mm", "auc_0_50mm",
        "r_auc_0_50mm", "pa_auc_0_50mm", "pck_cs", "pck_r", "pck_pa", "scale_l1_mm"})
    EXPECT_TRUE(e.contains(key) && e[key].is_null()) << key;
  EXPECT_EQ(e["count"], 0);
  const std::string table = summary_table(none);
  EXPECT_NE(table.find("CS-MPJPE                          n/a"), std::string::npos) << table;
  EXPECT_NE(table.find("scale L1                          n/a"), std::string::npos) << table;  // was left out
  EXPECT_EQ(table.find("0.000"), std::string::npos) << table;
}

// tests/data/metrics_cases.json holds metrics computed with scipy exactly as
// FreiHAND's eval.py does (tests/data/gen_metrics_cases.py): an exact
// similarity, a mirrored hand, a pure translation and noisy predictions.
// Bound 1e-12 m: both sides are float64; only the SVD routine differs.
TEST(Metrics, MatchesFreihandsEvalPyOnSharedCases) {
  std::ifstream f(SCALEHP_TEST_DATA "/metrics_cases.json");
  ASSERT_TRUE(f) << "missing tests/data/metrics_cases.json";
  const nlohmann::json doc = nlohmann::json::parse(f);
  ASSERT_EQ(doc["format"], "scalehp.metrics_cases.v1");
  auto joints = [](const nlohmann::json& j) {
    Joints3d m;
    for (int r = 0; r < kNumJoints; ++r)
      for (int c = 0; c < 3; ++c) m(r, c) = j[r][c].get<double>();
    return m;
  };
  const auto& e = doc["expected"];
  MetricAccumulator acc;
  for (std::size_t i = 0; i < doc["gt"].size(); ++i) {
    const Joints3d gt = joints(doc["gt"][i]), pred = joints(doc["pred"][i]);
    EXPECT_NEAR(pose_errors(gt, pred).pa_mpjpe, e["pa_per_sample"][i].get<double>(), 1e-12) << "sample " << i;
    acc.add_pose(gt, pred);
  }
  const MetricSummary s = acc.summary();
  EXPECT_NEAR(s.cs_mpjpe, e["cs_mpjpe"].get<double>(), 1e-12);
  EXPECT_NEAR(s.r_mpjpe, e["r_mpjpe"].get<double>(), 1e-12);
  EXPECT_NEAR(s.pa_mpjpe, e["pa_mpjpe"].get<double>(), 1e-12);
  EXPECT_NEAR(s.root_l2, e["root_l2"].get<double>(), 1e-12);
  for (int k = 0; k < 3; ++k) EXPECT_NEAR(s.root_abs[k], e["root_abs"][k].get<double>(), 1e-12);
  EXPECT_NEAR(s.auc_cs, e["auc_cs"].get<double>(), 1e-12);
  EXPECT_NEAR(s.auc_r, e["auc_r"].get<double>(), 1e-12);
  EXPECT_NEAR(s.auc_pa, e["auc_pa"].get<double>(), 1e-12);
  for (int k = 0; k < kPckSteps; ++k) {
    EXPECT_NEAR(s.pck_cs[k], e["pck_cs"][k].get<double>(), 1e-12) << k;
    EXPECT_NEAR(s.pck_pa[k], e["pck_pa"][k].get<double>(), 1e-12) << k;
  }
}

}  // namespace
}  // namespace scalehp
