// The least-squares translation solve of SPEC §6 (see solver.h and docs/SOLVER.md).
#include "solver.h"

#include <algorithm>
#include <cmath>
#include <string>

#include "error.h"
#include "number_text.h"

namespace scalehp {

const char* degeneracy_name(Degeneracy reason) {
  switch (reason) {
    case Degeneracy::none: return "none";
    case Degeneracy::non_finite_input: return "non_finite_input";
    case Degeneracy::bad_weights: return "bad_weights";
    case Degeneracy::non_positive_scale: return "non_positive_scale";
    case Degeneracy::flat_2d: return "flat_2d";
    case Degeneracy::behind_camera: return "behind_camera";
    case Degeneracy::non_finite_result: return "non_finite_result";
  }
  return "unknown";
}

template <typename T>
void check_intrinsics(const Intrinsics<T>& K) {
  if (!(std::isfinite(K.fx) && K.fx > 0) || !(std::isfinite(K.fy) && K.fy > 0))
    throw InputError("focal lengths must be positive and finite (fx = " + format_fixed(K.fx, 6) +
                     ", fy = " + format_fixed(K.fy, 6) + ")");
  if (!std::isfinite(K.cx) || !std::isfinite(K.cy))
    throw InputError("principal point must be finite (cx = " + format_fixed(K.cx, 6) +
                     ", cy = " + format_fixed(K.cy, 6) + ")");
}

namespace {

template <typename T>
SolverOutput<T> degenerate(Degeneracy reason) {
  SolverOutput<T> out;  // zeros
  out.degenerate = true;
  out.reason = reason;
  return out;
}

}  // namespace

template <typename T>
SolverOutput<T> solve_hand(const Intrinsics<T>& K, const SolverInput<T>& hand) {
  check_intrinsics(K);
  if (!hand.joints_2d.allFinite() || !hand.joints_rel.allFinite() || !std::isfinite(hand.scale))
    return degenerate<T>(Degeneracy::non_finite_input);
  JointWeights<T> w = JointWeights<T>::Ones();
  if (hand.weights) {
    w = *hand.weights;
    if (!w.allFinite() || (w.array() < T(0)).any()) return degenerate<T>(Degeneracy::bad_weights);
  }
  if (!(hand.scale > T(0))) return degenerate<T>(Degeneracy::non_positive_scale);

  // Root-subtract so that joint 0 is exactly the origin of the unit-scale frame.
  Joints3<T> J = hand.joints_rel;
  J.rowwise() -= hand.joints_rel.row(0);

  const T up = hand.joints_2d(0, 0), vp = hand.joints_2d(0, 1);
  T ata = 0, atb = 0, wsum = 0;
  for (int j = 1; j < kNumJoints; ++j) {
    const T u = hand.joints_2d(j, 0), v = hand.joints_2d(j, 1);
    const T au = u - up, av = v - vp;
    const T bu = K.fx * J(j, 0) - (u - K.cx) * J(j, 2);
    const T bv = K.fy * J(j, 1) - (v - K.cy) * J(j, 2);
    ata += w(j) * (au * au + av * av);
    atb += w(j) * (au * bu + av * bv);
    wsum += w(j);
  }
  // Flat: the weighted RMS 2D offset from the root, as an angle, is below the
  // threshold (or every weight is zero). Written without division so that a
  // zero weight sum is caught too.
  const T fmin = std::min(K.fx, K.fy);
  const T tau = T(kFlatAngleThreshold);
  if (!(wsum > T(0)) || !(ata > tau * tau * fmin * fmin * wsum)) return degenerate<T>(Degeneracy::flat_2d);

  const T tz = atb / ata;
  if (!std::isfinite(tz)) return degenerate<T>(Degeneracy::non_finite_result);
  if (!(tz > T(0))) return degenerate<T>(Degeneracy::behind_camera);

  SolverOutput<T> out;
  out.t_norm << (up - K.cx) / K.fx * tz, (vp - K.cy) / K.fy * tz, tz;
  out.root_cam = hand.scale * out.t_norm;
  out.joints_cam = hand.scale * (J.rowwise() + out.t_norm.transpose());
  if (!out.joints_cam.allFinite() || !out.root_cam.allFinite()) return degenerate<T>(Degeneracy::non_finite_result);
  return out;
}

template <typename T>
std::vector<SolverOutput<T>> solve_hands(const Intrinsics<T>& K, const std::vector<SolverInput<T>>& hands) {
  check_intrinsics(K);
  std::vector<SolverOutput<T>> out;
  out.reserve(hands.size());
  for (const SolverInput<T>& hand : hands) out.push_back(solve_hand(K, hand));
  return out;
}

template void check_intrinsics<float>(const Intrinsics<float>&);
template void check_intrinsics<double>(const Intrinsics<double>&);
template SolverOutput<float> solve_hand<float>(const Intrinsics<float>&, const SolverInput<float>&);
template SolverOutput<double> solve_hand<double>(const Intrinsics<double>&, const SolverInput<double>&);
template std::vector<SolverOutput<float>> solve_hands<float>(const Intrinsics<float>&,
                                                             const std::vector<SolverInput<float>>&);
template std::vector<SolverOutput<double>> solve_hands<double>(const Intrinsics<double>&,
                                                               const std::vector<SolverInput<double>>&);

}  // namespace scalehp
