// box_refine: Eigen reference and Vulkan dispatch (one fused shader instead of
// inverse_sigmoid + add + sigmoid: three dispatches and two intermediates).
#include "box_refine.h"

#include <algorithm>
#include <cmath>
#include <string>

#include "dispatch_grid.h"
#include "error.h"
#include "op.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {

RowMatrix box_refine_reference(const RowMatrix& delta, const RowMatrix& ref, float eps) {
  if (ref.cols() != 4 || delta.rows() != ref.rows() || delta.cols() < 1 || delta.cols() > 4)
    throw InputError("box_refine: delta must be [N, 1..4] and ref [N, 4] with the same N");
  RowMatrix out = ref;
  for (Eigen::Index n = 0; n < ref.rows(); ++n)
    for (Eigen::Index c = 0; c < delta.cols(); ++c) {
      const float x = std::min(std::max(ref(n, c), 0.f), 1.f);
      const float logit = std::log(std::max(x, eps) / std::max(1.f - x, eps));
      out(n, c) = 1.f / (1.f + std::exp(-(delta(n, c) + logit)));
    }
  return out;
}

namespace {

OpDef make_box_refine() {
  OpDef d;
  d.name = "box_refine";
  d.summary = "ref' = sigmoid(delta + inverse_sigmoid(ref)) on the first r coordinates of [N,4] boxes";
  d.inputs = {{"delta", "N,r (r<=4)"}, {"ref", "N,4"}};
  d.attrs = {{"eps", "1e-3", "clamp of inverse_sigmoid (SPEC 2)"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    const OpDef& def = get_op("box_refine");
    attrs.positive_f32("box_refine", "eps");
    if (in[1].size() != 2 || in[1][1] != 4 || in[1][0] == 0) shape_error(def, 1, in[1], "[N, 4]");
    if (in[0].size() != 2 || in[0][0] != in[1][0] || in[0][1] < 1 || in[0][1] > 4)
      shape_error(def, 0, in[0], "[N, r] with N=" + std::to_string(in[1][0]) + " and 1 <= r <= 4");
    return {in[1]};
  };
  d.cpu = [](CpuArgs& a) {
    const HostTensor &delta = *a.in[0], &ref = *a.in[1];
    store(*a.out[0],
          box_refine_reference(as_matrix(delta, delta.dim(0), delta.dim(1)), as_matrix(ref, ref.dim(0), 4),
                               a.attrs.positive_f32("box_refine", "eps")));
  };
  d.vulkan = [](VulkanArgs& a) {
    struct Push {
      int32_t N, r;
      float eps;
    } p{int32_t(a.in[1].dim(0)), int32_t(a.in[0].dim(1)), a.attrs.positive_f32("box_refine", "eps")};
    Kernel& k = a.ctx.kernel({"box_refine",
                              {Binding::storage_in(), Binding::storage_in(), Binding::storage_out()},
                              sizeof(Push),
                              {64u}});
    const Grid g = flat_grid(int64_t(p.N) * 4, 64);
    a.seq.dispatch(k, {a.in[0].range, a.in[1].range, a.out[0].range}, p, g.x, g.y, 1, a.label);
  };
  // Boxes are sigmoids; a few sit exactly on 0 or 1 or outside to reach the clamps.
  d.randomize = [](std::vector<HostTensor>& in, const Attrs&, std::mt19937& rng) {
    std::uniform_real_distribution<float> u(-0.05f, 1.05f), delta(-3.f, 3.f);
    for (int64_t i = 0; i < in[1].numel(); ++i) in[1].f32()[i] = i % 13 == 5 ? float(i % 2) : u(rng);
    for (int64_t i = 0; i < in[0].numel(); ++i) in[0].f32()[i] = delta(rng);
  };
  d.bench = {{"900 decoder queries", {{900, 4}, {900, 4}}, {}},
             {"43 hand tokens x K=4, xy", {{172, 2}, {172, 4}}, {}}};
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(box_refine, make_box_refine());

}  // namespace scalehp
