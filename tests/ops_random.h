#pragma once
// Fresh random inputs for the op tests: every run draws a new seed (printed on
// failure through SCOPED_TRACE by the callers) unless SCALEHP_TEST_SEED is set.
#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <random>

#include "eigen_types.h"

namespace scalehp::testing {

inline unsigned test_seed() {
  static const unsigned seed = [] {
    const char* s = std::getenv("SCALEHP_TEST_SEED");
    return s ? unsigned(std::strtoul(s, nullptr, 10)) : unsigned(std::random_device{}());
  }();
  return seed;
}

inline std::mt19937& rng() {
  static std::mt19937 gen(test_seed());
  return gen;
}

// Uniform in [lo, hi); never all zeros.
inline RowMatrix random_matrix(Eigen::Index rows, Eigen::Index cols, float lo = -1.f, float hi = 1.f) {
  std::uniform_real_distribution<float> u(lo, hi);
  RowMatrix m(rows, cols);
  for (Eigen::Index i = 0; i < m.size(); ++i) m.data()[i] = u(rng());
  return m;
}

inline Vector random_vector(Eigen::Index n, float lo = -1.f, float hi = 1.f) {
  return random_matrix(n, 1, lo, hi).col(0);
}

// max |a − b| / max(|b|max, floor): the error relative to the reference's
// magnitude, so that values near zero do not blow it up.
inline double max_rel_error(const RowMatrix& a, const RowMatrix& b, double floor = 1e-6) {
  if (a.rows() != b.rows() || a.cols() != b.cols()) return 1e30;
  double scale = floor;
  for (Eigen::Index i = 0; i < b.size(); ++i) scale = std::max(scale, std::abs(double(b.data()[i])));
  double worst = 0;
  for (Eigen::Index i = 0; i < a.size(); ++i) {
    const double d = std::abs(double(a.data()[i]) - double(b.data()[i]));
    if (!(d == d)) return 1e30;  // NaN
    worst = std::max(worst, d / scale);
  }
  return worst;
}

}  // namespace scalehp::testing
