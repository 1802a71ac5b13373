// topk (CPU) and gather_rows: reference and Vulkan dispatch.
#include "topk.h"

#include <algorithm>
#include <numeric>
#include <string>

#include "error.h"

namespace scalehp {

std::vector<int> topk_indices(const float* scores, int n, int k) {
  if (k < 0 || k > n)
    throw InputError("topk: k=" + std::to_string(k) + " must be in [0, " + std::to_string(n) + "]");
  std::vector<int> idx(static_cast<size_t>(n));
  std::iota(idx.begin(), idx.end(), 0);
  auto better = [scores](int a, int b) { return scores[a] > scores[b] || (scores[a] == scores[b] && a < b); };
  std::partial_sort(idx.begin(), idx.begin() + k, idx.end(), better);
  idx.resize(size_t(k));
  return idx;
}

RowMatrix gather_rows_reference(const RowMatrix& x, const std::vector<int>& idx) {
  RowMatrix out(Eigen::Index(idx.size()), x.cols());
  for (size_t i = 0; i < idx.size(); ++i) {
    if (idx[i] < 0 || idx[i] >= x.rows())
      throw InputError("gather_rows: index " + std::to_string(idx[i]) + " is outside [0, " +
                       std::to_string(x.rows()) + ")");
    out.row(Eigen::Index(i)) = x.row(idx[i]);
  }
  return out;
}

}  // namespace scalehp
