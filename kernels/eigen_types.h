#pragma once
// Eigen types shared by the ops' CPU references, and the bridge from the
// engine's HostTensor. Tensors are row-major: a [C,H,W] map is a C × (H·W)
// matrix, a token sequence [L, d] is L × d.
#include <Eigen/Core>
#include <cstring>

#include "tensor.h"

namespace scalehp {

using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using Vector = Eigen::VectorXf;
// Row-major matrices by reference, with any row stride: a RowMatrix, a block
// of its columns, or a Map of a tensor's rows, bound without a copy.
using ConstRowsRef = Eigen::Ref<const RowMatrix, 0, Eigen::OuterStride<>>;
using RowsRef = Eigen::Ref<RowMatrix, 0, Eigen::OuterStride<>>;

// A float32 tensor viewed as rows × cols (rows·cols must equal its size).
inline Eigen::Map<const RowMatrix> as_matrix(const HostTensor& t, int64_t rows, int64_t cols) {
  return Eigen::Map<const RowMatrix>(t.f32(), rows, cols);
}
inline Eigen::Map<const Vector> as_vector(const HostTensor& t) {
  return Eigen::Map<const Vector>(t.f32(), t.numel());
}
// A float32 output tensor viewed as rows × cols, to write in place.
inline Eigen::Map<RowMatrix> as_output(HostTensor& t, int64_t rows, int64_t cols) {
  return Eigen::Map<RowMatrix>(t.f32(), rows, cols);
}
// Copies m into an already allocated output of the same size.
inline void store(HostTensor& out, const RowMatrix& m) {
  std::memcpy(out.f32(), m.data(), size_t(m.size()) * sizeof(float));
}

}  // namespace scalehp
