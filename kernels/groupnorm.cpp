// groupnorm: Eigen reference and Vulkan dispatch.
#include "groupnorm.h"

#include <cmath>
#include <string>

#include "error.h"

namespace scalehp {

RowMatrix groupnorm_reference(const RowMatrix& x, const Vector& gamma, const Vector& beta, int groups,
                              float eps) {
  const Eigen::Index C = x.rows();
  if (groups <= 0 || C % groups != 0)
    throw InputError("groupnorm: " + std::to_string(C) + " channels cannot be split into " +
                     std::to_string(groups) + " groups");
  if (gamma.size() != C || beta.size() != C)
    throw InputError("groupnorm: gamma and beta must have C=" + std::to_string(C) + " values");
  const Eigen::Index per = C / groups;
  RowMatrix y(x.rows(), x.cols());
  for (int g = 0; g < groups; ++g) {
    // Statistics in double, two passes: the reference must not carry fp32 rounding.
    const auto block = x.middleRows(g * per, per).cast<double>();
    const double mean = block.mean();
    const double var = (block.array() - mean).square().mean();
    const double inv = 1.0 / std::sqrt(var + double(eps));
    for (Eigen::Index c = g * per; c < (g + 1) * per; ++c)
      y.row(c) = (((x.row(c).cast<double>().array() - mean) * inv * double(gamma[c])) + double(beta[c]))
                     .cast<float>();
  }
  return y;
}

}  // namespace scalehp
