// Row softmax over the last dimension with an optional additive mask ([M,N]
// per row, or [N] broadcast). A fully masked row (all -inf) gives zeros.
#include <Eigen/Core>
#include <cmath>

#include "bench_shapes.h"
#include "error.h"
#include "op.h"
#include "rowwise.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {
namespace {

std::vector<Shape> infer(const std::vector<Shape>& in, const Attrs&) {
  const OpDef& d = *find_op("softmax");
  const Shape &x = in[0], &mask = in[1];
  if (x.empty() || x.back() == 0) shape_error(d, 0, x, "[...,N] with N > 0");
  if (!mask.empty() && mask != x && mask != Shape{x.back()})
    shape_error(d, 1, mask, shape_str(x) + " or [" + std::to_string(x.back()) + "]");
  return {x};
}

void reference(CpuArgs& a) {
  const HostTensor& x = *a.in[0];
  const int64_t N = x.dim(-1), M = x.numel() / N;
  const HostTensor* mask = a.in[1];
  for (int64_t m = 0; m < M; ++m) {
    Eigen::ArrayXf v = Eigen::Map<const Eigen::ArrayXf>(x.f32() + m * N, N);
    if (mask) v += Eigen::Map<const Eigen::ArrayXf>(mask->f32() + (mask->numel() == N ? 0 : m * N), N);
    Eigen::Map<Eigen::ArrayXf> y(a.out[0]->f32() + m * N, N);
    const float mx = v.maxCoeff();
    if (std::isinf(mx) && mx < 0) {
      y.setZero();
      continue;
    }
    Eigen::ArrayXf e = (v - mx).exp();
    y = e / e.sum();
  }
}

struct Push {
  int32_t M, N, mask;
};

constexpr int64_t kLaneRowMax = 16;  // rows this short go one per lane

void record(VulkanArgs& a) {
  const DeviceTensor &x = a.in[0], &mask = a.in[1];
  const int64_t N = x.dim(-1), M = x.numel() / N;
  const bool vec4 = N % 4 == 0;
  // Short rows (the fusion block's 4 text tokens per head): a lane per row,
  // not a subgroup, else most lanes idle and the workgroups are many.
  const bool per_lane = N <= kLaneRowMax;
  const uint32_t width = subgroup_width(a.ctx);
  const int64_t rows_per_group = kRowsPerGroup * (per_lane ? width : 1);
  const Binding t = vec4 ? Binding::texel_vec4() : Binding::texel_float();
  // Per row of a workgroup's kRowsPerGroup, a subgroup per row: four strided passes.
  if (!per_lane) {
    const double passes = double((vec4 ? N / 4 : N) + width - 1) / width + 1;
    check_loop_iterations(a.ctx, "softmax", kRowsPerGroup * (1 + 4 * passes) + 1, "N=" + std::to_string(N));
  }
  KernelDesc kd{"softmax",
                {t, t, Binding::storage_out()},
                sizeof(Push),
                {width, uint32_t(kRowsPerGroup), vec4 ? 1u : 0u, per_lane ? 1u : 0u}};
  kd.one_subgroup = true;
  Kernel& k = a.ctx.kernel(kd);
  const int mode = !mask.present() ? 0 : mask.numel() == N && M != 1 ? 2 : 1;
  DeviceTensor x2{{M, N}, x.dtype, x.range}, y2{{M, N}, DType::F32, a.out[0].range};
  DeviceTensor m2 = mode == 1 ? DeviceTensor{{M, N}, DType::F32, mask.range} : x2;
  const int64_t chunk = rows_per_binding(a.ctx, N * 4, 64);
  for (int64_t r0 = 0; r0 < M; r0 += chunk) {
    const int64_t m = std::min(chunk, M - r0);
    Push p{int32_t(m), int32_t(N), mode};
    RowGrid g = row_grid(a.ctx, (m + rows_per_group - 1) / rows_per_group);
    BufferRange mr = mode == 1 ? row_slice(m2, r0, m).range : mode == 2 ? mask.range : x2.range;
    a.seq.dispatch(k, {row_slice(x2, r0, m).range, mr, row_slice(y2, r0, m).range}, p, g.x, g.y, 1, a.label);
  }
}

OpDef make_softmax() {
  OpDef d;
  d.name = "softmax";
  d.summary = "softmax over the last dimension of x + mask (mask optional, [..,N] or [N])";
  d.inputs = {{"x", "...,N"}, {"mask", "same as x, or N", DType::F32, true}};
  d.infer = infer;
  d.cpu = reference;
  d.vulkan = record;
  // Attention-shaped rows: 8 heads x queries x keys.
  using namespace bench;  // kernels/bench_shapes.h
  d.bench = {{"8 heads x 900 x 900 (decoder self-attn)", {{kHeads * kQueries, kQueries}}, {}},
             {"8 heads x 43 x 43 x K=4 (hand self-attn)", {{kHeads * kHandTokens, 43}}, {}},
             {"8 heads x 1000 x 1000 +mask", {{kHeads * 1000, 1000}, {1000}}, {}},
             {"fusion image probs, 4 heads x 4 text tokens (1280 px)", {{4 * 21760, 4}}, {}}};
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(softmax, make_softmax());

}  // namespace scalehp
