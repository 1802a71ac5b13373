#pragma once
// The analytic metric solver of SPEC §6: given a hand's 2D joints (pixels), its
// unit-scale root-relative 3D joints and its metric scale, find the translation
// that puts the 3D hand where the camera sees the 2D one. No learned parameters.
//
// With the root p = joint 0 at the origin of the unit-scale frame, every joint
// j != p gives two rows of a one-unknown least-squares problem in t_z:
//   A_j = [u_j - u_p ; v_j - v_p]
//   b_j = [fx*x_j - (u_j - cx)*z_j ; fy*y_j - (v_j - cy)*z_j]
//   t_z = (A^T W b) / (A^T W A),  t_x = (u_p - cx)/fx * t_z,  t_y = (v_p - cy)/fy * t_z
// and then root_cam = s * t_norm, joints_cam = s * (J_rel + t_norm).
// docs/SOLVER.md states the degenerate criteria and their thresholds.
#include <optional>
#include <vector>

#include <Eigen/Core>

namespace scalehp {

constexpr int kNumJoints = 21;

template <typename T>
using Joints2 = Eigen::Matrix<T, kNumJoints, 2, Eigen::RowMajor>;
template <typename T>
using Joints3 = Eigen::Matrix<T, kNumJoints, 3, Eigen::RowMajor>;
template <typename T>
using JointWeights = Eigen::Matrix<T, kNumJoints, 1>;

// Pinhole intrinsics in the image's pixels (u = fx*x/z + cx, integer u = pixel centre).
template <typename T>
struct Intrinsics {
  T fx, fy, cx, cy;
};

template <typename T>
struct SolverInput {
  Joints2<T> joints_2d;   // pixels
  Joints3<T> joints_rel;  // unit scale; root-subtracted by the solver if joint 0 is not 0
  T scale = T(0);         // metres (mean IMR bone length)
  // Optional per-joint weights (e.g. 2D confidences), >= 0. Joint j's weight
  // multiplies both of its rows; the root's weight is unused because the root
  // anchors every row (its 2D point fixes t_x/t_z and t_y/t_z).
  std::optional<JointWeights<T>> weights;
};

// Why a solve is degenerate. A degenerate solve returns zeros, never NaN.
enum class Degeneracy {
  none,
  non_finite_input,  // a 2D joint, 3D joint or the scale is NaN or infinite
  bad_weights,       // a weight is negative or not finite
  non_positive_scale,
  flat_2d,           // A^T W A ~ 0: the weighted 2D joints all sit on the root
  behind_camera,     // t_z <= 0
  non_finite_result, // overflow in the solve itself
};

const char* degeneracy_name(Degeneracy reason);

template <typename T>
struct SolverOutput {
  Eigen::Matrix<T, 3, 1> t_norm = Eigen::Matrix<T, 3, 1>::Zero();    // unit scale
  Eigen::Matrix<T, 3, 1> root_cam = Eigen::Matrix<T, 3, 1>::Zero();  // metres
  Joints3<T> joints_cam = Joints3<T>::Zero();                         // metres
  bool degenerate = false;
  Degeneracy reason = Degeneracy::none;
};

// Relative threshold of the flat_2d test: the solve is degenerate when the
// weighted RMS distance of the 2D joints from the root, divided by min(fx, fy),
// is at most this (an angle in radians).
constexpr double kFlatAngleThreshold = 1e-6;

// Throws InputError if fx or fy is not positive and finite, or cx, cy not finite.
template <typename T>
void check_intrinsics(const Intrinsics<T>& K);

template <typename T>
SolverOutput<T> solve_hand(const Intrinsics<T>& K, const SolverInput<T>& hand);

// The K hands of one image, solved independently with the image's intrinsics.
template <typename T>
std::vector<SolverOutput<T>> solve_hands(const Intrinsics<T>& K, const std::vector<SolverInput<T>>& hands);

}  // namespace scalehp
