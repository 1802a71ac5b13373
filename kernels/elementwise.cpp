// Elementwise ops: add, mul (b broadcast over a's leading dimensions),
// sigmoid, inverse_sigmoid (SPEC §2: clamp to [0,1], then eps), relu, gelu
// (exact erf), exp. One shader (shaders/elementwise.comp) serves them all.
#include <Eigen/Core>
#include <cmath>

#include "bench_shapes.h"
#include "error.h"
#include "gelu.h"
#include "op.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {
namespace {

enum Code : uint32_t { kAdd = 0, kMul, kSigmoid, kInverseSigmoid, kRelu, kGelu, kExp };

struct Push {
  uint32_t cols, rows, n, op;
  float eps;
  uint32_t bfull;
};

using Arr = Eigen::Map<const Eigen::ArrayXf>;
using ArrOut = Eigen::Map<Eigen::ArrayXf>;

constexpr uint32_t kGroup = 64, kRows = 16;  // invocations, rows per workgroup

void record(VulkanArgs& a, Code code) {
  const bool binary = code == kAdd || code == kMul;
  const DeviceTensor& x = a.in[0];
  const int64_t n = x.numel();
  if (n == 0) return;
  // Broadcast: rows of b's length. Otherwise any row length; 16384 keeps the grid small.
  const bool bfull = binary && a.in[1].numel() == n;
  const int64_t cols = binary && !bfull ? a.in[1].numel() : std::min<int64_t>((n + 3) / 4 * 4, 16384);
  const int64_t rows = (n + cols - 1) / cols;
  const bool vec4 = cols % 4 == 0;
  const Binding t = vec4 ? Binding::texel_vec4() : Binding::texel_float();
  Kernel& k = a.ctx.kernel(
      {"elementwise", {t, t, Binding::storage_out()}, sizeof(Push), {kGroup, vec4 ? 1u : 0u, kRows}});
  const float eps = code == kInverseSigmoid ? a.attrs.positive_f32("inverse_sigmoid", "eps") : 0.f;
  const uint32_t gx = uint32_t((cols + kGroup * (vec4 ? 4 : 1) - 1) / (kGroup * (vec4 ? 4 : 1)));
  // Row chunks: within maxStorageBufferRange and the grid's y limit.
  const int64_t chunk = std::min<int64_t>(rows_per_binding(a.ctx, cols * 4, 64),
                                          int64_t(a.ctx.info().max_workgroup_count[1]) * kRows / 64 * 64);
  DeviceTensor x2{{rows, cols}, x.dtype, x.range}, y2{{rows, cols}, DType::F32, a.out[0].range};
  DeviceTensor b2 = bfull ? DeviceTensor{{rows, cols}, DType::F32, a.in[1].range} : x2;
  for (int64_t r0 = 0; r0 < rows; r0 += chunk) {
    const int64_t m = std::min(chunk, rows - r0);
    DeviceTensor xs = row_slice(x2, r0, m), ys = row_slice(y2, r0, m);
    const int64_t elems = std::min(m * cols, n - r0 * cols);
    DeviceTensor bs = bfull ? row_slice(b2, r0, m) : xs;
    xs.range.size = ys.range.size = bs.range.size = uint64_t(elems) * 4;  // the last row may be partial
    if (vec4) ys.range.size = align_up(ys.range.size, 16);  // whole vec4 stores into the padding
    Push p{uint32_t(cols), uint32_t(m), uint32_t(elems), code, eps, bfull ? 1u : 0u};
    a.seq.dispatch(k,
                   {xs.range,
                    !binary ? xs.range
                    : bfull ? bs.range
                            : a.in[1].range,
                    ys.range},
                   p, gx, uint32_t((m + kRows - 1) / kRows), 1, a.label);
  }
}

void reference(CpuArgs& a, Code code) {
  const HostTensor& x = *a.in[0];
  HostTensor& y = *a.out[0];
  const int64_t n = x.numel();
  Arr X(x.f32(), n);
  ArrOut Y(y.f32(), n);
  if (code == kAdd || code == kMul) {
    const HostTensor& b = *a.in[1];
    const int64_t nb = b.numel();
    Arr B(b.f32(), nb);
    for (int64_t r = 0; r < n / nb; ++r) {
      if (code == kAdd)
        Y.segment(r * nb, nb) = X.segment(r * nb, nb) + B;
      else
        Y.segment(r * nb, nb) = X.segment(r * nb, nb) * B;
    }
    return;
  }
  switch (code) {
    case kSigmoid:
      Y = 1.f / (1.f + (-X).exp());
      break;
    case kInverseSigmoid: {
      const float eps = a.attrs.positive_f32("inverse_sigmoid", "eps");
      Eigen::ArrayXf c = X.max(0.f).min(1.f);
      Y = (c.max(eps) / (1.f - c).max(eps)).log();
      break;
    }
    case kRelu:
      Y = X.max(0.f);
      break;
    case kGelu:
      gelu(x.f32(), y.f32(), n);
      break;
    default:
      Y = X.exp();
      break;
  }
}

std::vector<Shape> same_shape(const std::vector<Shape>& in, const Attrs&) { return {in[0]}; }

OpDef unary(const char* name, Code code, const char* summary) {
  OpDef d;
  d.name = name;
  d.summary = summary;
  d.inputs = {{"x", "any"}};
  d.infer = same_shape;
  d.cpu = [code](CpuArgs& a) { reference(a, code); };
  d.vulkan = [code](VulkanArgs& a) { record(a, code); };
  d.bench = {{"1280px encoder tokens x d", {{20000, 256}}, {}},
             {"43 tokens x K=4 hands x d", {{172, 256}}, {}}};
  return d;
}

OpDef binary(const char* name, Code code, const char* summary) {
  OpDef d;
  d.name = name;
  d.summary = summary;
  d.inputs = {{"a", "any"}, {"b", "trailing dims of a (broadcast) or a's shape"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs&) -> std::vector<Shape> {
    const Shape &a = in[0], &b = in[1];
    bool trailing = b.size() <= a.size() && std::equal(b.rbegin(), b.rend(), a.rbegin());
    if (!trailing || numel(b) == 0) {
      throw InputError(std::string("input b has shape ") + shape_str(b) +
                       ", expected the trailing dimensions of a " + shape_str(a));
    }
    return {a};
  };
  d.cpu = [code](CpuArgs& a) { reference(a, code); };
  d.vulkan = [code](VulkanArgs& a) { record(a, code); };
  using namespace bench;  // kernels/bench_shapes.h
  d.bench = {{"1280px encoder tokens x d", {{kTokens1280, kDim}, {kTokens1280, kDim}}, {}},
             {"1280px tokens x d + bias", {{kTokens1280, kDim}, {kDim}}, {}},
             {"43 tokens x K=4 hands x d", {{kHandTokens, kDim}, {kHandTokens, kDim}}, {}}};
  return d;
}

OpDef inverse_sigmoid() {
  OpDef d = unary("inverse_sigmoid", kInverseSigmoid,
                  "log(clamp(x,eps)/clamp(1-x,eps)) after clamping x to [0,1] (SPEC §2)");
  d.attrs = {{"eps", "1e-3", "clamp of x and 1-x"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    attrs.positive_f32("inverse_sigmoid", "eps");  // log(0) otherwise
    return {in[0]};
  };
  // Probabilities, and a few exactly 0 or 1 and outside [0,1] to hit the clamps.
  d.randomize = [](std::vector<HostTensor>& in, const Attrs&, std::mt19937& rng) {
    std::uniform_real_distribution<float> u(-0.05f, 1.05f);
    for (int64_t i = 0; i < in[0].numel(); ++i) in[0].f32()[i] = i % 17 == 3 ? float(i % 2) : u(rng);
  };
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(add, binary("add", kAdd, "a + b, b broadcast over a's leading dimensions"));
SCALEHP_REGISTER_OP(mul, binary("mul", kMul, "a * b, b broadcast over a's leading dimensions"));
SCALEHP_REGISTER_OP(sigmoid, unary("sigmoid", kSigmoid, "1 / (1 + exp(-x))"));
SCALEHP_REGISTER_OP(inverse_sigmoid, inverse_sigmoid());
SCALEHP_REGISTER_OP(relu, unary("relu", kRelu, "max(x, 0)"));
SCALEHP_REGISTER_OP(gelu, unary("gelu", kGelu, "exact GELU, x * Phi(x) with erf"));
SCALEHP_REGISTER_OP(exp, unary("exp", kExp, "exp(x)"));

}  // namespace scalehp
