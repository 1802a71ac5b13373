// layernorm over the last dimension, with an optional fused residual add:
// y = LayerNorm(x + residual) · gamma + beta (the post-norm "add & norm").
// With rows=N0,N1,...: consecutive row groups, group g with gamma and beta
// [g·C, (g+1)·C) of [G·C] (the hand decoder's streams in one dispatch).
#include <Eigen/Core>

#include "bench_shapes.h"
#include "error.h"
#include "op.h"
#include "rowwise.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {
namespace {

using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

// The row groups: {M} without the attribute.
std::vector<int64_t> groups_of(const Attrs& attrs, int64_t M) {
  if (attrs.str("rows") == "all") return {M};
  return parse_row_groups("layernorm", attrs.str("rows"));
}

std::vector<Shape> infer(const std::vector<Shape>& in, const Attrs& attrs) {
  const OpDef& d = *find_op("layernorm");
  const Shape &x = in[0], &g = in[1], &b = in[2], &r = in[3];
  if (x.empty() || x.back() == 0) shape_error(d, 0, x, "[...,C] with C > 0");
  const std::vector<int64_t> rows = groups_of(attrs, numel(x) / x.back());
  int64_t M = 0;
  for (int64_t n : rows) M += n;
  if (M != numel(x) / x.back())
    shape_error(d, 0, x,
                "[...,C] with " + std::to_string(M) + " rows (the sum of rows=" + attrs.str("rows") + ")");
  const Shape c = {int64_t(rows.size()) * x.back()};
  if (g != c) shape_error(d, 1, g, shape_str(c));
  if (b != c) shape_error(d, 2, b, shape_str(c));
  if (!r.empty() && r != x) shape_error(d, 3, r, shape_str(x));
  attrs.positive_f32("layernorm", "eps");
  return {x};
}

void reference(CpuArgs& a) {
  const HostTensor& x = *a.in[0];
  const int64_t C = x.dim(-1), M = x.numel() / C;
  RowMat v = Eigen::Map<const RowMat>(x.f32(), M, C);
  if (a.in[3]) v += Eigen::Map<const RowMat>(a.in[3]->f32(), M, C);
  const float eps = a.attrs.positive_f32("layernorm", "eps");
  Eigen::Map<RowMat> y(a.out[0]->f32(), M, C);
  const std::vector<int64_t> rows = groups_of(a.attrs, M);
  int64_t m = 0;
  for (size_t g = 0; g < rows.size(); ++g) {
    Eigen::Map<const Eigen::RowVectorXf> gamma(a.in[1]->f32() + g * C, C), beta(a.in[2]->f32() + g * C, C);
    for (const int64_t end = m + rows[g]; m < end; ++m) {
      Eigen::RowVectorXf row = v.row(m);
      const float mean = row.mean();
      row.array() -= mean;
      const float var = row.squaredNorm() / float(C);
      y.row(m) = (row / std::sqrt(var + eps)).cwiseProduct(gamma) + beta;
    }
  }
}

struct Push {
  int32_t M, C, residual;
  float eps;
  int32_t groups;
  alignas(16) int32_t row_end[4];  // an ivec4 in the push-constant block (std430): 16-byte aligned
};
static_assert(sizeof(Push) == 48, "Push must match shaders/layernorm.comp's push-constant block");

void record(VulkanArgs& a) {
  const DeviceTensor &x = a.in[0], &r = a.in[3];
  const int64_t C = x.dim(-1), M = x.numel() / C;
  const uint32_t wg = subgroup_width(a.ctx);
  const bool vec4 = C % 4 == 0;
  const Binding t = vec4 ? Binding::texel_vec4() : Binding::texel_float();
  // Per row of a workgroup's kRowsPerGroup: the group search and three strided passes.
  const double passes = double((vec4 ? C / 4 : C) + wg - 1) / wg + 1;
  check_loop_iterations(a.ctx, "layernorm", kRowsPerGroup * (5 + 3 * passes) + 1, "C=" + std::to_string(C));
  KernelDesc kd{"layernorm",
                {t, t, t, t, Binding::storage_out()},
                sizeof(Push),
                {wg, uint32_t(kRowsPerGroup), vec4 ? 1u : 0u}};
  kd.one_subgroup = true;
  Kernel& k = a.ctx.kernel(kd);
  DeviceTensor x2{{M, C}, x.dtype, x.range}, y2{{M, C}, DType::F32, a.out[0].range};
  DeviceTensor r2 = r.present() ? DeviceTensor{{M, C}, DType::F32, r.range} : x2;
  const int64_t chunk = rows_per_binding(a.ctx, C * 4, 64);
  const std::vector<int64_t> rows = groups_of(a.attrs, M);
  if (rows.size() > 1 && M > chunk)
    throw InputError("layernorm: " + std::to_string(M) +
                     " rows in groups do not fit one storage-buffer binding");
  for (int64_t r0 = 0; r0 < M; r0 += chunk) {
    const int64_t m = std::min(chunk, M - r0);
    Push p{int32_t(m),           int32_t(C), r.present() ? 1 : 0, a.attrs.positive_f32("layernorm", "eps"),
           int32_t(rows.size()), {}};
    int64_t end = 0;  // read by the shader only between groups, so one group's end may pass the chunk's
    for (size_t g = 0; g < rows.size(); ++g) p.row_end[g] = int32_t(end += rows[g]);
    RowGrid g = row_grid(a.ctx, (m + kRowsPerGroup - 1) / kRowsPerGroup);
    a.seq.dispatch(k,
                   {row_slice(x2, r0, m).range, a.in[1].range, a.in[2].range, row_slice(r2, r0, m).range,
                    row_slice(y2, r0, m).range},
                   p, g.x, g.y, 1, a.label);
  }
}

OpDef make_layernorm() {
  OpDef d;
  d.name = "layernorm";
  d.summary = "LayerNorm over the last dimension of x (+ residual), then · gamma + beta";
  d.inputs = {{"x", "...,C"},
              {"gamma", "C (G*C with G row groups)"},
              {"beta", "C (G*C)"},
              {"residual", "same as x", DType::F32, true}};
  d.attrs = {{"eps", "1e-5", "added to the variance"},
             {"rows", "all",
              "all, or the counts of consecutive row groups with their own gamma/beta, e.g. 2,42,42"}};
  d.infer = infer;
  d.cpu = reference;
  d.vulkan = record;
  using namespace bench;  // kernels/bench_shapes.h
  for (int64_t m : {kTokens1280, kTokensSmall, kQueries, kHandTokens})
    d.bench.push_back(
        {std::to_string(m) + " tokens +res", {{m, kDim}, {kDim}, {kDim}, {m, kDim}}, {}, {"gamma", "beta"}});
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(layernorm, make_layernorm());

}  // namespace scalehp
