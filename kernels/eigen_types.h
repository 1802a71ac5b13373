#pragma once
// Eigen types shared by the ops' CPU references. Tensors are row-major: a
// [C,H,W] map is a C × (H·W) matrix, a token sequence [L, d] is L × d.
#include <Eigen/Core>

namespace scalehp {

using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using Vector = Eigen::VectorXf;

}  // namespace scalehp
