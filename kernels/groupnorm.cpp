// groupnorm: Eigen reference and Vulkan dispatch.
#include "groupnorm.h"

#include <cmath>
#include <string>
#include <utility>

#include "error.h"
#include "op.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {

RowMatrix groupnorm_reference(const RowMatrix& x, const Vector& gamma, const Vector& beta, int groups,
                              float eps) {
  const Eigen::Index C = x.rows();
  if (groups <= 0 || C % groups != 0)
    throw InputError("groupnorm: " + std::to_string(C) + " channels cannot be split into " +
                     std::to_string(groups) + " groups");
  if (gamma.size() != C || beta.size() != C)
    throw InputError("groupnorm: gamma and beta must have C=" + std::to_string(C) + " values");
  const Eigen::Index per = C / groups;
  RowMatrix y(x.rows(), x.cols());
  for (int g = 0; g < groups; ++g) {
    // Statistics in double, two passes: the reference must not carry fp32 rounding.
    const auto block = x.middleRows(g * per, per).cast<double>();
    const double mean = block.mean();
    const double var = (block.array() - mean).square().mean();
    const double inv = 1.0 / std::sqrt(var + double(eps));
    for (Eigen::Index c = g * per; c < (g + 1) * per; ++c)
      y.row(c) = (((x.row(c).cast<double>().array() - mean) * inv * double(gamma[c])) + double(beta[c]))
                     .cast<float>();
  }
  return y;
}

namespace {

// x is one image [C, H, W] or a token-major map [H·W, C] (rank 2, the
// backbone's layout). Returns (C, H·W).
std::pair<int64_t, int64_t> check_shapes(const OpDef& def, const std::vector<Shape>& in, int64_t groups) {
  if ((in[0].size() != 3 && in[0].size() != 2) || numel(in[0]) == 0)
    shape_error(def, 0, in[0], "[C, H, W] or token-major [H*W, C]");
  const bool tokens = in[0].size() == 2;
  const int64_t C = tokens ? in[0][1] : in[0][0], HW = tokens ? in[0][0] : in[0][1] * in[0][2];
  if (in[1] != Shape{C}) shape_error(def, 1, in[1], "[C] = [" + std::to_string(C) + "]");
  if (in[2] != Shape{C}) shape_error(def, 2, in[2], "[C] = [" + std::to_string(C) + "]");
  if (groups <= 0 || C % groups != 0)
    throw InputError("groupnorm: " + std::to_string(C) +
                     " channels cannot be split into groups=" + std::to_string(groups));
  return {C, HW};
}

struct GroupnormPush {
  int32_t C, HW, groups;
  float eps;
};

OpDef make_groupnorm() {
  OpDef d;
  d.name = "groupnorm";
  d.summary = "GroupNorm of one image: per group mean and biased variance over (C/G)*H*W, then gamma, beta";
  d.inputs = {{"x", "C,H,W or H*W,C"}, {"gamma", "C"}, {"beta", "C"}};
  d.attrs = {{"groups", "32", "number of groups G (C % G == 0)"}, {"eps", "1e-5", "added to the variance"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    check_shapes(get_op("groupnorm"), in, attrs.i("groups"));
    attrs.positive_f32("groupnorm", "eps");
    return {in[0]};
  };
  d.cpu = [](CpuArgs& a) {
    const HostTensor& x = *a.in[0];
    const auto [C, HW] =
        check_shapes(get_op("groupnorm"), {x.shape, a.in[1]->shape, a.in[2]->shape}, a.attrs.i("groups"));
    const int groups = int(a.attrs.i("groups"));
    const float eps = a.attrs.positive_f32("groupnorm", "eps");
    if (x.rank() == 3) {
      store(*a.out[0],
            groupnorm_reference(as_matrix(x, C, HW), as_vector(*a.in[1]), as_vector(*a.in[2]), groups, eps));
    } else {  // token-major: the same statistics on the transposed map
      const RowMatrix y = groupnorm_reference(as_matrix(x, HW, C).transpose(), as_vector(*a.in[1]),
                                              as_vector(*a.in[2]), groups, eps);
      store(*a.out[0], y.transpose());
    }
  };
  d.vulkan = [](VulkanArgs& a) {
    const DeviceTensor& x = a.in[0];
    const int64_t groups = a.attrs.i("groups");
    const auto [C, HW] = check_shapes(get_op("groupnorm"), {x.shape, a.in[1].shape, a.in[2].shape}, groups);
    Kernel& k = a.ctx.kernel(
        {"groupnorm",
         {Binding::texel_float(), Binding::storage_in(), Binding::storage_in(), Binding::storage_out()},
         sizeof(GroupnormPush),
         {a.ctx.info().subgroup_size, x.shape.size() == 2 ? 1u : 0u},
         /*one_subgroup=*/true});
    GroupnormPush p{int32_t(C), int32_t(HW), int32_t(groups), a.attrs.positive_f32("groupnorm", "eps")};
    a.seq.dispatch(k, {x.range, a.in[1].range, a.in[2].range, a.out[0].range}, p, uint32_t(groups), 1, 1,
                   a.label);
  };
  // Input projection of ScaleHP's detector at 1280×960: 256 channels, 32 groups, strides 8 and 64.
  d.bench = {{"input_proj level 0, 1280px", {{256, 120, 160}, {256}, {256}}, {}},
             {"input_proj level 0, 1280px, token-major", {{19200, 256}, {256}, {256}}, {}},
             {"input_proj level 3, 1280px", {{256, 15, 20}, {256}, {256}}, {}}};
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(groupnorm, make_groupnorm());

}  // namespace scalehp
