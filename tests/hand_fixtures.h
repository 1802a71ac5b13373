#pragma once
// Random hands and cameras for the solver, metrics and CLI tests.
#include <cmath>
#include <random>

#include <Eigen/Geometry>

#include "solver.h"

namespace scalehp::testing {

struct HandScene {
  Intrinsics<double> K;
  Joints3<double> joints_rel;  // unit scale, root 0
  Eigen::Vector3d t_norm;      // unit scale, in front of the camera
  double scale;                // metres
  Joints3<double> joints_cam() const { return scale * (joints_rel.rowwise() + t_norm.transpose()); }
  Joints2<double> joints_2d() const {
    Joints2<double> uv;
    for (int j = 0; j < kNumJoints; ++j) {
      const Eigen::RowVector3d p = joints_rel.row(j) + t_norm.transpose();
      uv(j, 0) = K.fx * p(0) / p(2) + K.cx;
      uv(j, 1) = K.fy * p(1) / p(2) + K.cy;
    }
    return uv;
  }
};

inline Intrinsics<double> random_intrinsics(std::mt19937& rng) {
  std::uniform_real_distribution<double> f(300.0, 2000.0), aspect(0.9, 1.1), c(-200.0, 1400.0);
  const double fx = f(rng);
  return {fx, fx * aspect(rng), c(rng), c(rng) * 0.6};
}

// A hand-sized random point set: bones about 1 unit long, so the hand spans
// about +-4 units in x, y and +-2 in depth; depth of the root 5..60 units.
inline HandScene random_scene(std::mt19937& rng) {
  std::uniform_real_distribution<double> xy(-4.0, 4.0), z(-2.0, 2.0), depth(5.0, 60.0), lateral(-0.35, 0.35),
      s(0.03, 0.06);
  HandScene h;
  h.K = random_intrinsics(rng);
  for (int j = 0; j < kNumJoints; ++j) h.joints_rel.row(j) << xy(rng), xy(rng), z(rng);
  h.joints_rel.row(0).setZero();
  const double tz = depth(rng);
  h.t_norm << lateral(rng) * tz, lateral(rng) * tz, tz;
  h.scale = s(rng);
  return h;
}

inline Eigen::Matrix3d random_rotation(std::mt19937& rng) {
  std::normal_distribution<double> n;
  Eigen::Quaterniond q(n(rng), n(rng), n(rng), n(rng));
  return q.normalized().toRotationMatrix();
}

}  // namespace scalehp::testing
