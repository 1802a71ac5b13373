// linear: y = act(x · wᵀ + b) + residual, w in PyTorch [out,in] layout.
// act = none | relu | gelu (exact erf); the residual is added after the
// activation (the FFN's second linear carries the residual, the first the act).
#include <Eigen/Core>
#include <cmath>

#include "error.h"
#include "op.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {
namespace {

using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using CMap = Eigen::Map<const RowMat>;
using Map = Eigen::Map<RowMat>;

int act_code(const std::string& s) {
  if (s == "none") return 0;
  if (s == "relu") return 1;
  if (s == "gelu") return 2;
  throw InputError("linear: act=" + s + " is not one of none|relu|gelu");
}

std::vector<Shape> infer(const OpDef& d, const std::vector<Shape>& in, const Attrs& attrs) {
  act_code(attrs.str("act"));
  const Shape &x = in[0], &w = in[1], &b = in[2], &r = in[3];
  if (x.size() != 2) shape_error(d, 0, x, "[M,K]");
  if (w.size() != 2 || w[1] != x[1]) shape_error(d, 1, w, "[N,K] with K=" + std::to_string(x[1]));
  if (!b.empty() && (b.size() != 1 || b[0] != w[0])) shape_error(d, 2, b, "[N] = [" + std::to_string(w[0]) + "]");
  Shape y = {x[0], w[0]};
  if (!r.empty() && r != y) shape_error(d, 3, r, shape_str(y));
  return {y};
}

void reference(CpuArgs& a) {
  const HostTensor &x = *a.in[0], &w = *a.in[1];
  const int64_t M = x.dim(0), K = x.dim(1), N = w.dim(0);
  CMap X(x.f32(), M, K), W(w.f32(), N, K);
  Map Y(a.out[0]->f32(), M, N);
  Y.noalias() = X * W.transpose();
  if (a.in[2]) Y.rowwise() += Eigen::Map<const Eigen::RowVectorXf>(a.in[2]->f32(), N);
  const int act = act_code(a.attrs.str("act"));
  if (act == 1) Y = Y.cwiseMax(0.f);
  if (act == 2) Y = Y.unaryExpr([](float v) { return 0.5f * v * std::erfc(-v / std::sqrt(2.f)); });
  if (a.in[3]) Y += CMap(a.in[3]->f32(), M, N);
}

struct Push {
  int32_t M, N, K, act, flags;
};

// Register tile per invocation (rows x columns). Measured on lavapipe:
// see the report of `scalehp bench ops`.
constexpr int kTileM = 8, kTileN = 8;

void record(VulkanArgs& a) {
  const DeviceTensor &x = a.in[0], &w = a.in[1], &b = a.in[2], &r = a.in[3], &y = a.out[0];
  const int64_t M = x.dim(0), K = x.dim(1), N = w.dim(0);
  const bool vec4 = K % 4 == 0;
  const Binding t = vec4 ? Binding::texel_vec4() : Binding::texel_float();
  const uint32_t wg = a.ctx.info().subgroup_size ? a.ctx.info().subgroup_size : 8;
  Kernel& k = a.ctx.kernel({"linear",
                            {t, t, Binding::texel_float(), Binding::texel_float(), Binding::storage_out()},
                            sizeof(Push),
                            {wg, uint32_t(kTileM), uint32_t(kTileN), vec4 ? 1u : 0u}});
  const int flags = (b.present() ? 1 : 0) | (r.present() ? 2 : 0);
  const int64_t cols_per_group = int64_t(wg) * kTileN;
  // Row chunks keep the output (and x) bindings within maxStorageBufferRange.
  const int64_t chunk = rows_per_binding(a.ctx, std::max(N, K) * 4, 64);
  for (int64_t r0 = 0; r0 < M; r0 += chunk) {
    const int64_t m = std::min(chunk, M - r0);
    DeviceTensor xs = row_slice(x, r0, m), ys = row_slice(y, r0, m);
    DeviceTensor rs = r.present() ? row_slice(r, r0, m) : xs;
    Push p{int32_t(m), int32_t(N), int32_t(K), act_code(a.attrs.str("act")), flags};
    a.seq.dispatch(k, {xs.range, w.range, b.present() ? b.range : w.range, rs.range, ys.range}, p,
                   uint32_t((N + cols_per_group - 1) / cols_per_group), uint32_t((m + kTileM - 1) / kTileM), 1,
                   a.label);
  }
}

OpDef make_linear() {
  OpDef d;
  d.name = "linear";
  d.summary = "y = act(x·wᵀ + b) + residual (w in PyTorch [out,in] layout)";
  d.inputs = {{"x", "M,K"}, {"w", "N,K"}, {"b", "N", DType::F32, true}, {"residual", "M,N", DType::F32, true}};
  d.attrs = {{"act", "none", "none|relu|gelu (exact erf)"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) { return infer(*find_op("linear"), in, attrs); };
  d.cpu = reference;
  d.vulkan = record;
  d.flops = [](const std::vector<Shape>& in, const Attrs&) { return 2.0 * in[0][0] * in[0][1] * in[1][0]; };
  // d = 256, FFN 2048; token counts: a 1280-px image (~20k encoder tokens),
  // a small default model (~1.3k), 900 queries, 43 tokens x K = 4 hands.
  for (int64_t m : {20000, 5000, 1000, 900, 172}) {
    const std::string tag = std::to_string(m) + " tokens";
    d.bench.push_back({tag + " d->d", {{m, 256}, {256, 256}, {256}}, {}});
    d.bench.push_back({tag + " d->ffn relu", {{m, 256}, {2048, 256}, {2048}}, {{"act", "relu"}}});
    d.bench.push_back({tag + " ffn->d +res", {{m, 2048}, {256, 2048}, {256}, {m, 256}}, {}});
  }
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(linear, make_linear());

}  // namespace scalehp
