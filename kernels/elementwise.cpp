// Elementwise ops: add, mul (b broadcast over a's leading dimensions),
// sigmoid, inverse_sigmoid (SPEC §2: clamp to [0,1], then eps), relu, gelu
// (exact erf), exp. One shader (shaders/elementwise.comp) serves them all.
#include <Eigen/Core>
#include <cmath>

#include "error.h"
#include "op.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {
namespace {

enum Code : uint32_t { kAdd = 0, kMul, kSigmoid, kInverseSigmoid, kRelu, kGelu, kExp };

struct Push {
  uint32_t n, nb, b0, op;
  float eps;
};

using Arr = Eigen::Map<const Eigen::ArrayXf>;
using ArrOut = Eigen::Map<Eigen::ArrayXf>;

void record(VulkanArgs& a, Code code) {
  const bool binary = code == kAdd || code == kMul;
  Kernel& k = a.ctx.kernel({"elementwise",
                            {Binding::texel_float(), Binding::texel_float(), Binding::storage_out()},
                            sizeof(Push),
                            {64}});
  const DeviceTensor& x = a.in[0];
  const DeviceTensor& b = binary ? a.in[1] : a.in[0];
  const int64_t n = x.numel(), nb = binary ? b.numel() : 1;
  const float eps = code == kInverseSigmoid ? float(a.attrs.f("eps")) : 0.f;
  // Chunks keep every output binding within maxStorageBufferRange.
  const int64_t chunk = rows_per_binding(a.ctx, 4, 64);
  for (int64_t i0 = 0; i0 < n; i0 += chunk) {
    int64_t m = std::min(chunk, n - i0);
    DeviceTensor xs{{n}, x.dtype, x.range}, ys{{n}, DType::F32, a.out[0].range};
    xs = row_slice(xs, i0, m);
    ys = row_slice(ys, i0, m);
    Push p{uint32_t(m), uint32_t(nb), uint32_t(i0 % nb), code, eps};
    uint32_t groups = uint32_t(std::min<int64_t>((m + 63) / 64, 4096));
    a.seq.dispatch(k, {xs.range, binary ? b.range : xs.range, ys.range}, p, groups, 1, 1, a.label);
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
    case kSigmoid: Y = 1.f / (1.f + (-X).exp()); break;
    case kInverseSigmoid: {
      const float eps = float(a.attrs.f("eps"));
      Eigen::ArrayXf c = X.max(0.f).min(1.f);
      Y = (c.max(eps) / (1.f - c).max(eps)).log();
      break;
    }
    case kRelu: Y = X.max(0.f); break;
    case kGelu:
      for (int64_t i = 0; i < n; ++i) Y[i] = 0.5f * X[i] * std::erfc(-X[i] / std::sqrt(2.f));
      break;
    default: Y = X.exp(); break;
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
  d.bench = {{"1280px encoder tokens x d", {{20000, 256}}, {}}, {"43 tokens x K=4 hands x d", {{172, 256}}, {}}};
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
      throw InputError(std::string("input b has shape ") + shape_str(b) + ", expected the trailing dimensions of a " +
                       shape_str(a));
    }
    return {a};
  };
  d.cpu = [code](CpuArgs& a) { reference(a, code); };
  d.vulkan = [code](VulkanArgs& a) { record(a, code); };
  d.bench = {{"1280px encoder tokens x d", {{20000, 256}, {20000, 256}}, {}},
             {"43 tokens x K=4 hands x d", {{172, 256}, {172, 256}}, {}}};
  return d;
}

OpDef inverse_sigmoid() {
  OpDef d = unary("inverse_sigmoid", kInverseSigmoid,
                  "log(clamp(x,eps)/clamp(1-x,eps)) after clamping x to [0,1] (SPEC §2)");
  d.attrs = {{"eps", "1e-3", "clamp of x and 1-x"}};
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
