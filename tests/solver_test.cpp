// The metric solver of SPEC §6 (engine/solver.h) against scenes whose
// translation is known, the shared test vectors, and degenerate inputs.
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <limits>
#include <random>

#include <nlohmann/json.hpp>

#include "error.h"
#include "hand_fixtures.h"
#include "hand_result.h"
#include "solver.h"

namespace scalehp {
namespace {

using testing::HandScene;
using testing::random_scene;

SolverInput<double> input_of(const HandScene& h) {
  SolverInput<double> in;
  in.joints_2d = h.joints_2d();
  in.joints_rel = h.joints_rel;
  in.scale = h.scale;
  return in;
}

template <typename T>
Intrinsics<T> cast(const Intrinsics<double>& K) {
  return {T(K.fx), T(K.fy), T(K.cx), T(K.cy)};
}

double relative(const Eigen::Vector3d& got, const Eigen::Vector3d& want) { return (got - want).norm() / want.norm(); }

// Exact 2D points: the solve inverts the projection. Bound 1e-9 relative: the
// arithmetic is a few dozen double operations on pixel values of O(1e3)
// (eps 2.2e-16), so any error above ~1e-12 would be a wrong equation.
TEST(Solver, RecoversTheTranslationOfRandomHandsDouble) {
  std::mt19937 rng(11);
  for (int trial = 0; trial < 300; ++trial) {
    const HandScene h = random_scene(rng);
    const SolverOutput<double> out = solve_hand(h.K, input_of(h));
    ASSERT_FALSE(out.degenerate) << "trial " << trial;
    EXPECT_LT(relative(out.t_norm, h.t_norm), 1e-9) << "trial " << trial;
    EXPECT_LT(relative(out.root_cam, h.scale * h.t_norm), 1e-9) << "trial " << trial;
    EXPECT_LT((out.joints_cam - h.joints_cam()).norm() / h.joints_cam().norm(), 1e-9) << "trial " << trial;
  }
}

// Float: inputs rounded to float (relative 6e-8) and float arithmetic; the
// A^T A normal equation squares the conditioning of the 2D spread, so 1e-5.
TEST(Solver, RecoversTheTranslationOfRandomHandsFloat) {
  std::mt19937 rng(12);
  for (int trial = 0; trial < 300; ++trial) {
    const HandScene h = random_scene(rng);
    SolverInput<float> in;
    in.joints_2d = h.joints_2d().cast<float>();
    in.joints_rel = h.joints_rel.cast<float>();
    in.scale = float(h.scale);
    const SolverOutput<float> out = solve_hand(cast<float>(h.K), in);
    ASSERT_FALSE(out.degenerate) << "trial " << trial;
    EXPECT_LT(relative(out.t_norm.cast<double>(), h.t_norm), 1e-5) << "trial " << trial;
    EXPECT_LT((out.joints_cam.cast<double>() - h.joints_cam()).norm() / h.joints_cam().norm(), 1e-5);
  }
}

TEST(Solver, BatchOfHandsMatchesOneByOne) {
  std::mt19937 rng(13);
  const Intrinsics<double> K = testing::random_intrinsics(rng);
  std::vector<SolverInput<double>> hands;
  for (int k = 0; k < 7; ++k) {
    HandScene h = random_scene(rng);
    h.K = K;
    hands.push_back(input_of(h));
  }
  hands[3].joints_2d.rowwise() = hands[3].joints_2d.row(0);  // one degenerate hand in the batch
  const auto batch = solve_hands(K, hands);
  ASSERT_EQ(batch.size(), hands.size());
  for (std::size_t k = 0; k < hands.size(); ++k) {
    const SolverOutput<double> one = solve_hand(K, hands[k]);
    EXPECT_EQ(batch[k].degenerate, k == 3);
    EXPECT_EQ(batch[k].t_norm, one.t_norm);
    EXPECT_EQ(batch[k].joints_cam, one.joints_cam);
  }
}

TEST(Solver, RootSubtractsJointsRel) {
  std::mt19937 rng(14);
  const HandScene h = random_scene(rng);
  SolverInput<double> in = input_of(h);
  in.joints_rel.rowwise() += Eigen::RowVector3d(0.7, -2.5, 1.25);
  const SolverOutput<double> out = solve_hand(h.K, in);
  ASSERT_FALSE(out.degenerate);
  EXPECT_LT(relative(out.t_norm, h.t_norm), 1e-9);
  EXPECT_LT((out.joints_cam - h.joints_cam()).norm() / h.joints_cam().norm(), 1e-9);
}

// With 2D noise the solve error has an exact bound: b = A t_z holds for the
// clean system, so t̂_z - t_z = Â^T(δb - δA t_z) / Â^T Â, and Cauchy-Schwarz
// gives |t̂_z - t_z| <= ||δb - δA t_z|| / ||Â||. The mean error also grows
// linearly with the noise (smoothly, no blow-up) from 0.01 px to 1 px.
TEST(Solver, NoiseDegradesSmoothlyWithinTheLeastSquaresBound) {
  std::mt19937 rng(15);
  const double sigmas[] = {0.01, 0.1, 1.0};
  double mean_err[3] = {0, 0, 0};
  const int trials = 200;
  for (int trial = 0; trial < trials; ++trial) {
    const HandScene h = random_scene(rng);
    const Joints2<double> clean = h.joints_2d();
    for (int si = 0; si < 3; ++si) {
      std::normal_distribution<double> noise(0.0, sigmas[si]);
      SolverInput<double> in = input_of(h);
      for (int j = 0; j < kNumJoints; ++j) in.joints_2d.row(j) += Eigen::RowVector2d(noise(rng), noise(rng));
      const SolverOutput<double> out = solve_hand(h.K, in);
      ASSERT_FALSE(out.degenerate);
      // The bound, from the clean and noisy stacked rows.
      const double tz = h.t_norm(2);
      double num = 0, den = 0;
      for (int j = 1; j < kNumJoints; ++j)
        for (int c = 0; c < 2; ++c) {
          const double f = c == 0 ? h.K.fx : h.K.fy, pc = c == 0 ? h.K.cx : h.K.cy;
          const double a_hat = in.joints_2d(j, c) - in.joints_2d(0, c);
          const double a = clean(j, c) - clean(0, c);
          const double b_hat = f * h.joints_rel(j, c) - (in.joints_2d(j, c) - pc) * h.joints_rel(j, 2);
          const double b = f * h.joints_rel(j, c) - (clean(j, c) - pc) * h.joints_rel(j, 2);
          const double r = (b_hat - b) - (a_hat - a) * tz;
          num += r * r;
          den += a_hat * a_hat;
        }
      EXPECT_LE(std::abs(out.t_norm(2) - tz), std::sqrt(num / den) * (1 + 1e-9) + 1e-12)
          << "trial " << trial << " sigma " << sigmas[si];
      mean_err[si] += relative(out.t_norm, h.t_norm) / trials;
    }
  }
  // Linear regime: a tenfold noise gives a five- to twentyfold error.
  for (int si = 1; si < 3; ++si) {
    const double ratio = mean_err[si] / mean_err[si - 1];
    EXPECT_GT(ratio, 5.0) << "sigma " << sigmas[si];
    EXPECT_LT(ratio, 20.0) << "sigma " << sigmas[si];
  }
  // At 1 px the mean relative error of t_norm is small: these hands span
  // 40-600 px, and 20 joints average the noise.
  EXPECT_LT(mean_err[2], 0.02);
  EXPECT_GT(mean_err[0], 0.0);
}

TEST(Solver, WeightsSelectJoints) {
  std::mt19937 rng(16);
  for (int trial = 0; trial < 20; ++trial) {
    const HandScene h = random_scene(rng);
    SolverInput<double> in = input_of(h);
    // Ruin three joints' 2D points and give them weight 0: the solve is exact again.
    JointWeights<double> w = JointWeights<double>::Constant(0.8);
    for (int j : {2, 9, 20}) {
      in.joints_2d.row(j) += Eigen::RowVector2d(40.0, -25.0);
      w(j) = 0.0;
    }
    const SolverOutput<double> unweighted = solve_hand(h.K, in);
    EXPECT_GT(relative(unweighted.t_norm, h.t_norm), 1e-4);
    in.weights = w;
    const SolverOutput<double> weighted = solve_hand(h.K, in);
    ASSERT_FALSE(weighted.degenerate);
    EXPECT_LT(relative(weighted.t_norm, h.t_norm), 1e-9);
    // Scaling every weight changes nothing; the root's weight is unused.
    in.weights = JointWeights<double>(w * 37.0);
    (*in.weights)(0) = 0.0;
    EXPECT_LT(relative(solve_hand(h.K, in).t_norm, weighted.t_norm), 1e-12);
  }
}

void expect_degenerate(const SolverOutput<double>& out, Degeneracy reason) {
  EXPECT_TRUE(out.degenerate);
  EXPECT_EQ(out.reason, reason) << degeneracy_name(out.reason);
  EXPECT_TRUE(out.t_norm.isZero() && out.root_cam.isZero() && out.joints_cam.isZero());
}

TEST(Solver, DegenerateInputsAreFlaggedNeverNaN) {
  std::mt19937 rng(17);
  const HandScene h = random_scene(rng);
  const double nan = std::numeric_limits<double>::quiet_NaN(), inf = std::numeric_limits<double>::infinity();
  SolverInput<double> in = input_of(h);

  // Every 2D joint on the root: A = 0.
  in.joints_2d.rowwise() = in.joints_2d.row(0);
  expect_degenerate(solve_hand(h.K, in), Degeneracy::flat_2d);

  // Spread of 1e-7 * min(f) (below the 1e-6 threshold), then 1e-5 (above it).
  const double fmin = std::min(h.K.fx, h.K.fy);
  in = input_of(h);
  const Eigen::RowVector2d root = in.joints_2d.row(0);
  Joints2<double> spread = in.joints_2d.rowwise() - root;
  spread /= spread.rowwise().norm().maxCoeff();
  in.joints_2d = (spread * (1e-7 * fmin)).rowwise() + root;
  expect_degenerate(solve_hand(h.K, in), Degeneracy::flat_2d);
  in.joints_2d = (spread * (1e-5 * fmin)).rowwise() + root;
  EXPECT_NE(solve_hand(h.K, in).reason, Degeneracy::flat_2d);

  // The point-mirrored hand explains the same image from behind the camera.
  in = input_of(h);
  in.joints_rel = -h.joints_rel;
  expect_degenerate(solve_hand(h.K, in), Degeneracy::behind_camera);

  in = input_of(h);
  in.joints_2d(7, 1) = nan;
  expect_degenerate(solve_hand(h.K, in), Degeneracy::non_finite_input);
  in = input_of(h);
  in.joints_rel(3, 2) = inf;
  expect_degenerate(solve_hand(h.K, in), Degeneracy::non_finite_input);
  in = input_of(h);
  in.scale = nan;
  expect_degenerate(solve_hand(h.K, in), Degeneracy::non_finite_input);
  in.scale = 0.0;
  expect_degenerate(solve_hand(h.K, in), Degeneracy::non_positive_scale);
  in.scale = -0.04;
  expect_degenerate(solve_hand(h.K, in), Degeneracy::non_positive_scale);

  in = input_of(h);
  in.weights = JointWeights<double>::Ones();
  (*in.weights)(5) = -0.1;
  expect_degenerate(solve_hand(h.K, in), Degeneracy::bad_weights);
  (*in.weights)(5) = nan;
  expect_degenerate(solve_hand(h.K, in), Degeneracy::bad_weights);
  in.weights = JointWeights<double>::Zero();
  expect_degenerate(solve_hand(h.K, in), Degeneracy::flat_2d);
  // Only the root weighted is as good as none.
  (*in.weights)(0) = 1.0;
  expect_degenerate(solve_hand(h.K, in), Degeneracy::flat_2d);

  // Values so large that A^T A overflows.
  in = input_of(h);
  in.joints_2d *= 1e300;
  const SolverOutput<double> huge = solve_hand(h.K, in);
  EXPECT_TRUE(huge.degenerate);
  EXPECT_TRUE(huge.t_norm.allFinite() && huge.joints_cam.allFinite());
}

// A 2D layout far wider than the 3D one pulls the solve close to the camera: t_z > 0 (not
// degenerate), yet joints end up behind it, which joints_behind_camera counts.
TEST(Solver, JointsBehindTheCameraAreCounted) {
  std::mt19937 rng(19);
  int implausible = 0;
  for (int trial = 0; trial < 200; ++trial) {
    const HandScene h = random_scene(rng);
    HandResult good;
    set_solution(good, solve_hand(h.K, input_of(h)));
    ASSERT_FALSE(good.degenerate) << "trial " << trial;
    EXPECT_EQ(joints_behind_camera(good), 0) << "trial " << trial;

    SolverInput<double> in = input_of(h);
    const Eigen::RowVector2d root = in.joints_2d.row(0);
    in.joints_2d = ((in.joints_2d.rowwise() - root) * 40.0).rowwise() + root;
    const SolverOutput<double> out = solve_hand(h.K, in);
    if (out.degenerate) continue;
    HandResult wide;
    set_solution(wide, out);
    int want = 0;
    for (int j = 0; j < kNumJoints; ++j) want += out.joints_cam(j, 2) <= 0.0 ? 1 : 0;
    EXPECT_EQ(joints_behind_camera(wide), want) << "trial " << trial;
    EXPECT_EQ(to_json(wide)["joints_behind_camera"].get<int>(), want) << "trial " << trial;
    EXPECT_LT(joints_behind_camera(wide), kNumJoints) << "trial " << trial;  // the root is in front
    implausible += want > 0 ? 1 : 0;
    wide.degenerate = true;
    EXPECT_EQ(joints_behind_camera(wide), 0) << "trial " << trial;
    EXPECT_EQ(to_json(wide)["joints_behind_camera"].get<int>(), 0) << "trial " << trial;
  }
  EXPECT_GT(implausible, 20);  // the case arises, so the counts above were tested
}

TEST(Solver, BadIntrinsicsAreAnInputError) {
  std::mt19937 rng(18);
  const HandScene h = random_scene(rng);
  const double nan = std::numeric_limits<double>::quiet_NaN();
  for (Intrinsics<double> K : {Intrinsics<double>{0.0, 500, 320, 240}, Intrinsics<double>{500, -1, 320, 240},
                               Intrinsics<double>{nan, 500, 320, 240}, Intrinsics<double>{500, 500, nan, 240}}) {
    EXPECT_THROW(solve_hand(K, input_of(h)), InputError);
    EXPECT_THROW(solve_hands(K, {input_of(h)}), InputError);
  }
}

// tests/data/solver_cases.json, written by tests/data/gen_solver_cases.py
// (numpy float64), is reproduced to 1e-9 relative to each value's magnitude.
Eigen::MatrixXd mat(const nlohmann::json& j) {
  Eigen::MatrixXd m(j.size(), j[0].size());
  for (std::size_t r = 0; r < j.size(); ++r)
    for (std::size_t c = 0; c < j[r].size(); ++c) m(r, c) = j[r][c].get<double>();
  return m;
}

TEST(Solver, ReproducesTheSharedTestVectors) {
  std::ifstream f(SCALEHP_TEST_DATA "/solver_cases.json");
  ASSERT_TRUE(f) << "missing tests/data/solver_cases.json";
  const nlohmann::json doc = nlohmann::json::parse(f);
  ASSERT_EQ(doc["format"], "scalehp.solver_cases.v1");
  ASSERT_GE(doc["cases"].size(), 10u);
  int degenerate = 0;
  for (const auto& c : doc["cases"]) {
    const std::string name = c["name"];
    const Eigen::MatrixXd k = mat(c["K"]);
    const Intrinsics<double> K{k(0, 0), k(1, 1), k(0, 2), k(1, 2)};
    SolverInput<double> in;
    in.joints_2d = mat(c["joints_2d"]);
    in.joints_rel = mat(c["joints_rel"]);
    in.scale = c["scale"];
    if (!c["weights"].is_null()) in.weights = JointWeights<double>(mat(nlohmann::json::array({c["weights"]})).transpose());
    const SolverOutput<double> out = solve_hand(K, in);
    const auto& e = c["expected"];
    EXPECT_EQ(out.degenerate, e["degenerate"].get<bool>()) << name;
    degenerate += out.degenerate;
    auto close = [&](const Eigen::MatrixXd& got, const Eigen::MatrixXd& want, const char* what) {
      ASSERT_EQ(got.size(), want.size()) << name << " " << what;
      double magnitude = 1.0, err = 0.0;
      for (Eigen::Index i = 0; i < want.size(); ++i) {
        magnitude = std::max(magnitude, std::abs(want.data()[i]));
        err = std::max(err, std::abs(got.data()[i] - want.data()[i]));
      }
      EXPECT_LE(err, 1e-9 * magnitude) << name << " " << what;
    };
    close(out.t_norm.transpose(), mat(nlohmann::json::array({e["t_norm"]})), "t_norm");
    close(out.root_cam.transpose(), mat(nlohmann::json::array({e["root_cam"]})), "root_cam");
    close(out.joints_cam, mat(e["joints_cam"]), "joints_cam");
  }
  EXPECT_GE(degenerate, 1);
}

}  // namespace
}  // namespace scalehp
