// topk (CPU) and gather_rows: reference and Vulkan dispatch.
//
// Why top-k runs on the CPU in both backends: selecting the 900 best of the
// 25 500 encoder scores of a 1280×960 image takes 0.17–0.35 ms here
// (topk_indices, median of 51 runs on a loaded 2-core machine, 25 500 and
// 34 000 scores), and the scores are a memcpy away on lavapipe (host-visible
// device memory). A GPU sort would be a bitonic network over 32 768 padded
// scores: 120 dependent dispatches, about 3 ms at the 27 µs per-dispatch floor
// measured in PERF_NOTES.md, before any work. The model ends the encoder
// stage's submit at the scores, selects here, and gathers with gather_rows
// on the device.
#include "topk.h"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <string>

#include "dispatch_grid.h"
#include "error.h"
#include "op.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {

std::vector<int> topk_indices(const float* scores, int n, int k) {
  if (k < 0 || k > n)
    throw InputError("topk: k=" + std::to_string(k) + " must be in [0, " + std::to_string(n) + "]");
  std::vector<int> idx(static_cast<size_t>(n));
  std::iota(idx.begin(), idx.end(), 0);
  // NaN ranks below every number (a run with the finite check off, `scalehp
  // parity`, reaches here with them); a comparison with NaN would break the
  // strict weak order that nth_element and sort need.
  auto key = [scores](int i) { return std::isnan(scores[i]) ? -INFINITY : scores[i]; };
  auto better = [&key](int a, int b) { return key(a) > key(b) || (key(a) == key(b) && a < b); };
  // nth_element + sort of the k best: O(S + k log k). `better` is a strict
  // total order (ties by index), so the result is exactly the sorted prefix.
  if (k < n) std::nth_element(idx.begin(), idx.begin() + k, idx.end(), better);
  idx.resize(size_t(k));
  std::sort(idx.begin(), idx.end(), better);
  return idx;
}

namespace {

// InputError for the first of the n indices outside [0, rows): the reference's check, and
// OpDef::check_value's for the kernel, which reads x[idx[i]] unchecked.
void check_gather_indices(const int32_t* idx, int64_t n, int64_t rows) {
  for (int64_t i = 0; i < n; ++i)
    if (idx[i] < 0 || idx[i] >= rows)
      throw InputError("gather_rows: index " + std::to_string(idx[i]) + " is outside [0, " +
                       std::to_string(rows) + ")");
}

}  // namespace

RowMatrix gather_rows_reference(const RowMatrix& x, const std::vector<int>& idx) {
  check_gather_indices(idx.data(), int64_t(idx.size()), x.rows());
  RowMatrix out(Eigen::Index(idx.size()), x.cols());
  for (size_t i = 0; i < idx.size(); ++i) out.row(Eigen::Index(i)) = x.row(idx[i]);
  return out;
}

namespace {

OpDef make_gather_rows() {
  OpDef d;
  d.name = "gather_rows";
  d.summary = "out[i] = x[idx[i]]: rows of a token matrix picked by index (query selection)";
  d.inputs = {{"x", "S,C"}, {"idx", "K", DType::I32}};
  d.infer = [](const std::vector<Shape>& in, const Attrs&) -> std::vector<Shape> {
    if (in[0].size() != 2 || in[0][0] == 0) shape_error(get_op("gather_rows"), 0, in[0], "[S, C]");
    if (in[1].size() != 1 || in[1][0] == 0) shape_error(get_op("gather_rows"), 1, in[1], "[K]");
    return {{in[1][0], in[0][1]}};
  };
  // The kernel reads x[idx[i]] unchecked (an index past S read another tensor's bytes).
  d.check_value = [](size_t input, const HostTensor& v, const std::vector<Shape>& in, const Attrs&) {
    if (input == 1) check_gather_indices(v.i32(), v.numel(), in[0][0]);
  };
  d.cpu = [](CpuArgs& a) {
    const HostTensor &x = *a.in[0], &idx = *a.in[1];
    std::vector<int> rows(idx.i32(), idx.i32() + idx.numel());
    store(*a.out[0], gather_rows_reference(as_matrix(x, x.dim(0), x.dim(1)), rows));
  };
  d.vulkan = [](VulkanArgs& a) {
    struct Push {
      int32_t K, C, S;
    } p{int32_t(a.in[1].dim(0)), int32_t(a.in[0].dim(1)), int32_t(a.in[0].dim(0))};
    Kernel& k = a.ctx.kernel({"gather_rows",
                              {Binding::storage_in(), Binding::storage_in(), Binding::storage_out()},
                              sizeof(Push),
                              {64u}});
    const Grid g = flat_grid(int64_t(p.K) * p.C, 64);
    a.seq.dispatch(k, {a.in[0].range, a.in[1].range, a.out[0].range}, p, g.x, g.y, 1, a.label);
  };
  // Indices in range, with repeats (top-k never repeats, the op allows it).
  d.randomize = [](std::vector<HostTensor>& in, const Attrs&, std::mt19937& rng) {
    std::uniform_int_distribution<int32_t> u(0, int32_t(in[0].dim(0) - 1));
    for (int64_t i = 0; i < in[1].numel(); ++i) in[1].i32()[i] = u(rng);
  };
  d.bench = {{"900 of the 1280px encoder tokens", {{25500, 256}, {900}}, {}}};
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(gather_rows, make_gather_rows());

}  // namespace scalehp
