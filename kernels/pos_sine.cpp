// Sine position embeddings: Eigen references and Vulkan dispatch.
#include "pos_sine.h"

#include <cmath>
#include <string>
#include <vector>

#include "dispatch_grid.h"
#include "error.h"
#include "op.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {
namespace {

constexpr double kTwoPi = 6.283185307179586;

// The divisors T^(k/F) of the even k < F, in double: computed once per call
// instead of once per value (the same pow, so the same bits).
std::vector<double> divisors(int feats, double temperature) {
  std::vector<double> t;
  for (int k = 0; k < feats; k += 2) t.push_back(std::pow(temperature, double(k) / feats));
  return t;
}

// Writes the `feats` values of one coordinate v (already scaled by 2π):
// sin(v / T^(k/F)) at even k, cos of the same angle at k + 1.
template <typename Row>
void embed(Row&& out, double v, const std::vector<double>& dim_t) {
  for (size_t i = 0; i < dim_t.size(); ++i) {
    const double a = v / dim_t[i];
    out(Eigen::Index(2 * i)) = float(std::sin(a));
    out(Eigen::Index(2 * i + 1)) = float(std::cos(a));
  }
}

void check_feats(int feats) {
  if (feats <= 0 || feats % 2 != 0) throw InputError("pos_sine: feats must be a positive even number");
}

}  // namespace

RowMatrix pos_sine2d_reference(int H, int W, int feats, float temperature) {
  check_feats(feats);
  if (H <= 0 || W <= 0) throw InputError("pos_sine2d: H and W must be positive");
  const double eps = 1e-6;
  const std::vector<double> dim_t = divisors(feats, temperature);
  // Separable: the y half of a token depends on its row only, the x half on
  // its column only. One table of each, then copies: the same values as one
  // embed per token (5.5 M sin/cos at a 1280-px stride-8 level, now 36 k).
  RowMatrix ys(H, feats), xs(W, feats);
  for (int i = 0; i < H; ++i) embed(ys.row(i), (i + 1) / (H + eps) * kTwoPi, dim_t);
  for (int j = 0; j < W; ++j) embed(xs.row(j), (j + 1) / (W + eps) * kTwoPi, dim_t);
  RowMatrix out(Eigen::Index(H) * W, 2 * feats);
  for (int i = 0; i < H; ++i)
    for (int j = 0; j < W; ++j) {
      const Eigen::Index t = Eigen::Index(i) * W + j;
      out.row(t).segment(0, feats) = ys.row(i);
      out.row(t).segment(feats, feats) = xs.row(j);
    }
  return out;
}

RowMatrix pos_sine_boxes_reference(const RowMatrix& boxes, int feats, float temperature) {
  check_feats(feats);
  const int dims = int(boxes.cols());
  if (dims != 2 && dims != 4) throw InputError("pos_sine_boxes: boxes must be [N, 2] or [N, 4]");
  static const int kOrder[4] = {1, 0, 2, 3};  // y, x, w, h
  RowMatrix out(boxes.rows(), Eigen::Index(feats) * dims);
  const std::vector<double> dim_t = divisors(feats, temperature);
  for (Eigen::Index n = 0; n < boxes.rows(); ++n)
    for (int c = 0; c < dims; ++c)
      embed(out.row(n).segment(Eigen::Index(c) * feats, feats), double(boxes(n, kOrder[c])) * kTwoPi, dim_t);
  return out;
}

namespace {

// Inverse frequencies T^(-2k/F) = hi[k/8]·lo[k%8] for k < F/2 ≤ 64, in double.
void frequency_tables(int64_t feats, double temperature, float lo[8], float hi[8]) {
  if (feats <= 0 || feats % 2 != 0 || feats > 128)
    throw InputError("pos_sine: the Vulkan kernel needs an even feats <= 128, got " + std::to_string(feats));
  for (int i = 0; i < 8; ++i) {
    lo[i] = float(std::pow(temperature, -2.0 * i / double(feats)));
    hi[i] = float(std::pow(temperature, -16.0 * i / double(feats)));
  }
}

struct MapPush {
  int32_t H, W, F;
  float scale_y, scale_x;
  float lo[8], hi[8];
};

struct BoxPush {
  int32_t N, dims, F;
  float lo[8], hi[8];
};

// T^(k/F) divides the positions: a temperature of 0 or less gave NaN on both backends.
void check_temperature(const char* op, const Attrs& attrs) {
  const double t = attrs.f("temperature");
  if (std::isfinite(t)) attrs.f32("temperature");  // the CPU reference's is a float32
  if (!(t > 0 && std::isfinite(t)))
    throw InputError(std::string(op) + ": temperature must be a positive number, got " +
                     attrs.str("temperature"));
}

OpDef make_pos_sine2d() {
  OpDef d;
  d.name = "pos_sine2d";
  d.summary =
      "2-D sine position embedding of a feature map (normalized, [pos_y, pos_x], sin/cos interleaved)";
  d.inputs = {{"x", "C,H,W (only its shape is used)"}};
  d.attrs = {{"feats", "128", "values per axis F"}, {"temperature", "20", "T"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    if (in[0].size() != 3 || numel(in[0]) == 0) shape_error(get_op("pos_sine2d"), 0, in[0], "[C, H, W]");
    const int64_t F = attrs.i("feats");
    if (F <= 0 || F % 2) throw InputError("pos_sine2d: feats must be a positive even number");
    check_temperature("pos_sine2d", attrs);
    return {{in[0][1] * in[0][2], 2 * F}};
  };
  d.cpu = [](CpuArgs& a) {
    store(*a.out[0], pos_sine2d_reference(int(a.in[0]->dim(1)), int(a.in[0]->dim(2)), int(a.attrs.i("feats")),
                                          a.attrs.f32("temperature")));
  };
  d.vulkan = [](VulkanArgs& a) {
    const int64_t H = a.in[0].dim(1), W = a.in[0].dim(2), F = a.attrs.i("feats");
    MapPush p{int32_t(H),
              int32_t(W),
              int32_t(F),
              float(6.283185307179586 / (double(H) + 1e-6)),
              float(6.283185307179586 / (double(W) + 1e-6)),
              {},
              {}};
    frequency_tables(F, a.attrs.f("temperature"), p.lo, p.hi);
    Kernel& k = a.ctx.kernel({"pos_sine2d", {Binding::storage_out()}, sizeof(MapPush), {64u}});
    const Grid g = flat_grid(H * W * F, 64);
    a.seq.dispatch(k, {a.out[0].range}, p, g.x, g.y, 1, a.label);
  };
  d.bench = {{"stride-8 level, 1280px", {{256, 120, 160}}, {}}};
  return d;
}

OpDef make_pos_sine_boxes() {
  OpDef d;
  d.name = "pos_sine_boxes";
  d.summary = "sine embedding of 2-d (x,y) / 4-d (cx,cy,w,h) references, output order y,x[,w,h]";
  d.inputs = {{"boxes", "N,2 or N,4"}};
  d.attrs = {{"feats", "128", "values per coordinate F"}, {"temperature", "10000", "T"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    if (in[0].size() != 2 || (in[0][1] != 2 && in[0][1] != 4) || in[0][0] == 0)
      shape_error(get_op("pos_sine_boxes"), 0, in[0], "[N, 2] or [N, 4]");
    const int64_t F = attrs.i("feats");
    if (F <= 0 || F % 2) throw InputError("pos_sine_boxes: feats must be a positive even number");
    check_temperature("pos_sine_boxes", attrs);
    return {{in[0][0], in[0][1] * F}};
  };
  d.cpu = [](CpuArgs& a) {
    const HostTensor& b = *a.in[0];
    store(*a.out[0], pos_sine_boxes_reference(as_matrix(b, b.dim(0), b.dim(1)), int(a.attrs.i("feats")),
                                              a.attrs.f32("temperature")));
  };
  d.vulkan = [](VulkanArgs& a) {
    const int64_t N = a.in[0].dim(0), dims = a.in[0].dim(1), F = a.attrs.i("feats");
    BoxPush p{int32_t(N), int32_t(dims), int32_t(F), {}, {}};
    frequency_tables(F, a.attrs.f("temperature"), p.lo, p.hi);
    Kernel& k = a.ctx.kernel(
        {"pos_sine_boxes", {Binding::storage_in(), Binding::storage_out()}, sizeof(BoxPush), {64u}});
    const Grid g = flat_grid(N * dims * F / 2, 64);
    a.seq.dispatch(k, {a.in[0].range, a.out[0].range}, p, g.x, g.y, 1, a.label);
  };
  // Reference boxes are sigmoids: coordinates in [0, 1].
  d.randomize = [](std::vector<HostTensor>& in, const Attrs&, std::mt19937& rng) {
    std::uniform_real_distribution<float> u(0.f, 1.f);
    for (int64_t i = 0; i < in[0].numel(); ++i) in[0].f32()[i] = u(rng);
  };
  d.bench = {{"900 decoder queries", {{900, 4}}, {}}, {"43 hand tokens x K=4", {{172, 4}}, {}}};
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(pos_sine2d, make_pos_sine2d());
SCALEHP_REGISTER_OP(pos_sine_boxes, make_pos_sine_boxes());

}  // namespace scalehp
