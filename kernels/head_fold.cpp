// head_fold: per-head products of a short sequence x [T, H·D] with a weight,
// for the image–text fusion block (engine/detector.cpp), where T is the text
// length (4) and the weight is one of the image-side projections. Folding the
// text into the weight first turns each [S, E] image projection into an
// [S, H·T] one (docs/DECISIONS.md, "The fusion block, folded").
//
//   y[h·T + t, n] = scale · Σ_j x[t, h·D + j] · w[h·D + j, n]      w [H·D, N], y [H·T, N]
//   transposed:   y[n, h·T + t] = scale · Σ_j w[n, h·D + j] · x[t, h·D + j]   w [N, H·D], y [N, H·T]
//                 (a vector w [H·D] is one row, and y is then the vector [H·T])
// An optional factor s [N] multiplies every y[·, n] (transposed: y[n, ·]):
// the fusion block's gamma_v, folded in with the values.
//
// The CPU backend is the Eigen product per head; the shader is one dot
// product per output element (the op is ~T·E·N multiply-adds, a few
// microseconds of work).
#include <string>

#include "dispatch_grid.h"
#include "eigen_types.h"
#include "error.h"
#include "op.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {
namespace {

struct Dims {
  int64_t T, H, D, N;
  bool transposed, vector;
};

Dims dims_of(const std::vector<Shape>& in, const Attrs& at) {
  const OpDef& def = get_op("head_fold");
  const int64_t H = at.i("heads");
  const bool tr = at.i("transposed") != 0;
  if (H <= 0) throw InputError("head_fold: heads=" + std::to_string(H) + " must be positive");
  const Shape &x = in[0], &w = in[1];
  if (x.size() != 2 || x[0] == 0 || x[1] == 0 || x[1] % H != 0)
    shape_error(def, 0, x, "[T, H·D] with H·D a multiple of heads=" + std::to_string(H));
  const int64_t E = x[1];
  const bool vector = tr && w == Shape{E};  // one row, N = 1
  if (!vector && (w.size() != 2 || w[tr ? 1 : 0] != E || w[tr ? 0 : 1] == 0))
    shape_error(def, 1, w,
                tr ? "[N, " + std::to_string(E) + "] or [" + std::to_string(E) + "]"
                   : "[" + std::to_string(E) + ", N]");
  const Dims d{x[0], H, E / H, vector ? 1 : w[tr ? 0 : 1], tr, vector};
  if (in.size() > 2 && !in[2].empty() && in[2] != Shape{d.N})
    shape_error(def, 2, in[2], "[" + std::to_string(d.N) + "]");
  return d;
}

void reference(CpuArgs& a) {
  const HostTensor* s = a.in[2];
  const Dims d = dims_of({a.in[0]->shape, a.in[1]->shape, s ? s->shape : Shape{}}, a.attrs);
  const float scale = a.attrs.f32("scale");
  const auto x = as_matrix(*a.in[0], d.T, d.H * d.D);
  if (!d.transposed) {
    const auto w = as_matrix(*a.in[1], d.H * d.D, d.N);
    auto y = as_output(*a.out[0], d.H * d.T, d.N);
    for (int64_t h = 0; h < d.H; ++h)
      y.middleRows(h * d.T, d.T).noalias() =
          scale * (x.middleCols(h * d.D, d.D) * w.middleRows(h * d.D, d.D));
    if (s) y.array().rowwise() *= Eigen::Map<const Eigen::ArrayXf>(s->f32(), d.N).transpose();
  } else {
    const auto w = as_matrix(*a.in[1], d.N, d.H * d.D);
    auto y = as_output(*a.out[0], d.N, d.H * d.T);
    for (int64_t h = 0; h < d.H; ++h)
      y.middleCols(h * d.T, d.T).noalias() =
          scale * (w.middleCols(h * d.D, d.D) * x.middleCols(h * d.D, d.D).transpose());
    if (s) y.array().colwise() *= Eigen::Map<const Eigen::ArrayXf>(s->f32(), d.N);
  }
}

struct Push {
  int32_t T, H, D, N, transposed, has_s;
  float scale;
};

void record(VulkanArgs& a) {
  const DeviceTensor& s = a.in[2];
  const Dims d = dims_of({a.in[0].shape, a.in[1].shape, s.present() ? s.shape : Shape{}}, a.attrs);
  Push p{int32_t(d.T),         int32_t(d.H),        int32_t(d.D),        int32_t(d.N),
         d.transposed ? 1 : 0, s.present() ? 1 : 0, a.attrs.f32("scale")};
  constexpr uint32_t wg = 64;
  check_loop_iterations(a.ctx, "head_fold", double(d.D) + 8, "D=" + std::to_string(d.D));
  Kernel& k = a.ctx.kernel(
      {"head_fold",
       {Binding::texel_float(), Binding::texel_float(), Binding::texel_float(), Binding::storage_out()},
       sizeof(Push),
       {wg}});
  const Grid g = flat_grid(d.H * d.T * d.N, wg);
  a.seq.dispatch(k, {a.in[0].range, a.in[1].range, s.present() ? s.range : a.in[0].range, a.out[0].range}, p,
                 g.x, g.y, 1, a.label);
}

OpDef make_head_fold() {
  OpDef d;
  d.name = "head_fold";
  d.summary =
      "per-head x·w: y[h·T+t, n] = scale·s[n]·Σ_j x[t, h·D+j]·w[h·D+j, n] (transposed: w [N,H·D], y [N,H·T]; "
      "s optional)";
  d.inputs = {{"x", "T,H*D"}, {"w", "H*D,N (transposed: N,H*D or H*D)"}, {"s", "N", DType::F32, true}};
  d.attrs = {{"heads", "1", "number of heads H"},
             {"scale", "1", "factor on every product"},
             {"transposed", "0", "1: w is [N, H·D] and y is [N, H·T]"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& at) -> std::vector<Shape> {
    const Dims x = dims_of(in, at);  // checks s
    at.f32("scale");
    if (x.vector) return {Shape{x.H * x.T}};
    if (x.transposed) return {Shape{x.N, x.H * x.T}};
    return {Shape{x.H * x.T, x.N}};
  };
  d.flops = [](const std::vector<Shape>& in, const Attrs& at) {
    const Dims x = dims_of(in, at);
    return 2.0 * double(x.T) * double(x.H * x.D) * double(x.N);
  };
  d.cpu = reference;
  d.vulkan = record;
  // ScaleHP's fusion block (gdino-swint): 4 text tokens, 4 heads of 256, d = 256.
  d.bench = {{"text into v_proj (4 tokens, 4 heads x 256)", {{4, 1024}, {1024, 256}}, {{"heads", "4"}}},
             {"text into out_v_proj and gamma_v, transposed",
              {{4, 1024}, {256, 1024}, {256}},
              {{"heads", "4"}, {"transposed", "1"}}}};
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(head_fold, make_head_fold());

}  // namespace scalehp
