// attention: Eigen reference (unfused) and the fused Vulkan dispatch.
#include "attention.h"

#include <cmath>
#include <limits>
#include <string>

#include "error.h"

namespace scalehp {

AttentionShape attention_shape(const RowMatrix& q, const RowMatrix& k, const RowMatrix& v, int heads,
                               const RowMatrix* mask) {
  if (heads <= 0) throw InputError("attention: heads must be positive");
  if (q.cols() % heads != 0)
    throw InputError("attention: q has " + std::to_string(q.cols()) + " columns, not a multiple of heads=" +
                     std::to_string(heads));
  if (k.cols() != q.cols() || v.cols() != q.cols())
    throw InputError("attention: q, k and v must have the same number of columns (H*D)");
  if (k.rows() != v.rows()) throw InputError("attention: k and v must have the same number of rows (Lk)");
  if (q.rows() == 0 || k.rows() == 0) throw InputError("attention: empty q or k");
  AttentionShape s{int(q.rows()), int(k.rows()), heads, int(q.cols() / heads), false};
  if (mask) {
    if (mask->cols() != s.Lk || (mask->rows() != s.Lq && mask->rows() != Eigen::Index(s.Lq) * heads))
      throw InputError("attention: mask must be [Lq, Lk] = [" + std::to_string(s.Lq) + ", " +
                       std::to_string(s.Lk) + "] or [heads*Lq, Lk], got [" + std::to_string(mask->rows()) +
                       ", " + std::to_string(mask->cols()) + "]");
    s.mask_per_head = mask->rows() != s.Lq || heads == 1;
  }
  return s;
}

void softmax_rows_inplace(RowMatrix& s) {
  for (Eigen::Index i = 0; i < s.rows(); ++i) {
    const float m = s.row(i).maxCoeff();
    if (m == -std::numeric_limits<float>::infinity()) {
      s.row(i).setZero();
      continue;
    }
    s.row(i) = (s.row(i).array() - m).exp();
    s.row(i) /= s.row(i).sum();
  }
}

RowMatrix attention_reference(const RowMatrix& q, const RowMatrix& k, const RowMatrix& v, int heads,
                              const RowMatrix* mask) {
  const AttentionShape s = attention_shape(q, k, v, heads, mask);
  const float scale = 1.0f / std::sqrt(float(s.head_dim));
  RowMatrix out(s.Lq, q.cols());
  for (int h = 0; h < heads; ++h) {
    const Eigen::Index c0 = Eigen::Index(h) * s.head_dim;
    RowMatrix scores = (q.middleCols(c0, s.head_dim) * k.middleCols(c0, s.head_dim).transpose()) * scale;
    if (mask) scores += s.mask_per_head ? RowMatrix(mask->middleRows(Eigen::Index(h) * s.Lq, s.Lq)) : *mask;
    softmax_rows_inplace(scores);
    out.middleCols(c0, s.head_dim) = scores * v.middleCols(c0, s.head_dim);
  }
  return out;
}

}  // namespace scalehp
