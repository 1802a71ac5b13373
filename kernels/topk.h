#pragma once
// Query selection and box refinement helpers.
// - topk: indices of the k largest scores, best first, ties broken by the lower
//   index. Runs on the CPU in both backends (see topk.cpp for the measurement).
// - gather_rows: out[i] = x[idx[i]] for a token matrix x[S, C].
#include <vector>

#include "eigen_types.h"

namespace scalehp {

std::vector<int> topk_indices(const float* scores, int n, int k);
RowMatrix gather_rows_reference(const RowMatrix& x, const std::vector<int>& idx);

}  // namespace scalehp
