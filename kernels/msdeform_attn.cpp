// msdeform_attn: Eigen reference (core and module) and Vulkan dispatch.
#include "msdeform_attn.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>
#include <type_traits>

#include "dispatch_grid.h"
#include "error.h"
#include "graph.h"
#include "op.h"
#include "parallel.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {

namespace {

// The first token of each level in a value of S tokens; InputError unless
// every level shape is positive and together they cover exactly S tokens.
std::vector<int64_t> level_starts(const std::vector<LevelShape>& levels, int64_t S) {
  std::vector<int64_t> start;
  int64_t total = 0;
  for (const LevelShape& l : levels) {
    if (l.H <= 0 || l.W <= 0) throw InputError("msdeform_attn: every level shape must be positive");
    start.push_back(total);
    total += int64_t(l.H) * l.W;
  }
  if (total != S)
    throw InputError("msdeform_attn: the level shapes cover " + std::to_string(total) +
                     " tokens but value has S=" + std::to_string(S));
  return start;
}

// msdeform_shape for S value tokens of `channels` = M·D columns.
MsDeformShape checked_shape(Eigen::Index S, Eigen::Index channels, const std::vector<LevelShape>& levels,
                            int heads, int points, const RowMatrix& loc, const RowMatrix& weights) {
  MsDeformShape s;
  if (heads <= 0 || points <= 0) throw InputError("msdeform_attn: heads and points must be positive");
  if (levels.empty()) throw InputError("msdeform_attn: shapes must list at least one level");
  if (channels % heads != 0)
    throw InputError("msdeform_attn: value has " + std::to_string(channels) +
                     " columns, not a multiple of heads=" + std::to_string(heads));
  s.S = int(S);
  s.M = heads;
  s.D = int(channels / heads);
  s.L = int(levels.size());
  s.P = points;
  s.Lq = int(loc.rows());
  s.levels = levels;
  for (int64_t start : level_starts(levels, s.S)) s.level_start.push_back(int(start));
  const long samples = long(s.M) * s.L * s.P;
  if (loc.cols() != samples * 2)
    throw InputError("msdeform_attn: loc must be [Lq, M*L*P*2] = [Lq, " + std::to_string(samples * 2) + "]");
  if (weights.rows() != loc.rows() || weights.cols() != samples)
    throw InputError("msdeform_attn: weights must be [Lq, M*L*P] = [" + std::to_string(s.Lq) + ", " +
                     std::to_string(samples) + "]");
  return s;
}

// Calls fn(token, weight) for every corner of the bilinear sample at
// normalized (x, y) on a level of H×W tokens from `start` that lies inside the
// map: weight = attention weight a × bilinear weight.
template <class Fn>
inline void for_each_corner(float x, float y, float a, int64_t start, int H, int W, Fn&& fn) {
  const float h = y * H - 0.5f, w = x * W - 0.5f;
  if (!(h > -1.f && w > -1.f && h < H && w < W)) return;
  const int h0 = int(std::floor(h)), w0 = int(std::floor(w));
  const float lh = h - h0, lw = w - w0;
  const int ys[2] = {h0, h0 + 1}, xs[2] = {w0, w0 + 1};
  const float wy[2] = {1.f - lh, lh}, wx[2] = {1.f - lw, lw};
  if (h0 >= 0 && w0 >= 0 && h0 + 1 < H && w0 + 1 < W) {  // all four inside: the same corners, unchecked
    const int64_t t = start + int64_t(h0) * W + w0;
    fn(t, a * wy[0] * wx[0]);
    fn(t + 1, a * wy[0] * wx[1]);
    fn(t + W, a * wy[1] * wx[0]);
    fn(t + W + 1, a * wy[1] * wx[1]);
    return;
  }
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 2; ++j) {
      if (ys[i] < 0 || ys[i] >= H || xs[j] < 0 || xs[j] >= W) continue;
      fn(start + int64_t(ys[i]) * W + xs[j], a * wy[i] * wx[j]);
    }
}

// The same for all of query q's samples of head m, from [Lq, M·L·P·2]
// locations and [Lq, M·L·P] weights.
template <class Fn>
void for_each_corner(const MsDeformShape& s, const RowMatrix& loc, const RowMatrix& weights, Eigen::Index q,
                     int m, Fn&& fn) {
  for (int l = 0; l < s.L; ++l)
    for (int p = 0; p < s.P; ++p) {
      const int sample = (m * s.L + l) * s.P + p;
      for_each_corner(loc(q, 2 * sample), loc(q, 2 * sample + 1), weights(q, sample), s.level_start[l],
                      s.levels[l].H, s.levels[l].W, fn);
    }
}

// out[0, D) += weight · v[0, D): one corner of a head's sample. Every path
// that samples on the CPU adds its corners with this loop, so that they
// agree to the bit; kD > 0 fixes D at compile time.
template <int kD>
inline void add_scaled(float* __restrict out, const float* __restrict v, float weight, int D) {
  const int n = kD > 0 ? kD : D;
  for (int c = 0; c < n; ++c) out[c] += weight * v[c];
}

template <int kD>
void add_corners(const MsDeformShape& s, const RowMatrix& value, const RowMatrix& loc,
                 const RowMatrix& weights, Eigen::Index q, int m, float* out) {
  const Eigen::Index C = value.cols();
  const float* v = value.data() + int64_t(m) * s.D;
  for_each_corner(s, loc, weights, q, m,
                  [&](int64_t token, float weight) { add_scaled<kD>(out, v + token * C, weight, s.D); });
}

// Calls f(std::integral_constant<int, kD>()) with kD = D for the head sizes
// models use (8, 16, 32, 64), else with kD = 0 (D at run time).
template <class F>
void with_head_dim(int D, F&& f) {
  switch (D) {
    case 8:
      return f(std::integral_constant<int, 8>());
    case 16:
      return f(std::integral_constant<int, 16>());
    case 32:
      return f(std::integral_constant<int, 32>());
    case 64:
      return f(std::integral_constant<int, 64>());
    default:
      return f(std::integral_constant<int, 0>());
  }
}

// Sampling location of one offset pair `off` against the reference `ref` of
// its level: 2-d references move by offsets in pixels of the level, 4-d
// references by offsets in fractions of half the box, spread over P points.
inline void sample_location(const float* ref, int ref_dim, const float* off, const LevelShape& level,
                            int points, float* x, float* y) {
  if (ref_dim == 2) {
    *x = ref[0] + off[0] / float(level.W);
    *y = ref[1] + off[1] / float(level.H);
  } else {
    *x = ref[0] + off[0] / float(points) * ref[2] * 0.5f;
    *y = ref[1] + off[1] / float(points) * ref[3] * 0.5f;
  }
}

// Softmax of n logits: exp of each minus their maximum, summed in order.
inline void softmax_group(const float* in, int n, float* out) {
  float top = in[0];
  for (int i = 1; i < n; ++i) top = std::max(top, in[i]);
  float sum = 0.f;
  for (int i = 0; i < n; ++i) sum += (out[i] = std::exp(in[i] - top));
  for (int i = 0; i < n; ++i) out[i] /= sum;
}

}  // namespace

MsDeformShape msdeform_shape(const RowMatrix& value, const std::vector<LevelShape>& levels, int heads,
                             int points, const RowMatrix& loc, const RowMatrix& weights) {
  return checked_shape(value.rows(), value.cols(), levels, heads, points, loc, weights);
}

RowMatrix msdeform_attn_reference(const RowMatrix& value, const std::vector<LevelShape>& levels, int heads,
                                  int points, const RowMatrix& loc, const RowMatrix& weights) {
  const MsDeformShape s = msdeform_shape(value, levels, heads, points, loc, weights);
  RowMatrix out = RowMatrix::Zero(s.Lq, Eigen::Index(s.M) * s.D);
  // Queries on every core: each writes only its own row.
  with_head_dim(s.D, [&](auto kD) {
    parallel_for(s.Lq, 8.0 * s.Lq * s.M * s.L * s.P * s.D, [&](int64_t q0, int64_t q1) {
      for (int64_t q = q0; q < q1; ++q)
        for (int m = 0; m < s.M; ++m)
          add_corners<decltype(kD)::value>(s, value, loc, weights, q, m,
                                           out.data() + q * out.cols() + m * s.D);
    });
  });
  return out;
}

namespace {

// One head's output of msdeform_sample_proj from its sampled input channels
// and the sum of its corner weights inside a map: the head's D rows of
// value_proj applied to them, plus the bias times that sum.
void project_head(const float* sampled, float inside, const RowMatrix& proj_w, const Vector& proj_b,
                  int64_t m, int64_t D, float* out) {
  const Eigen::Index C = proj_w.cols(), c0 = Eigen::Index(m * D);
  Eigen::Map<Eigen::RowVectorXf>(out, D) =
      Eigen::Map<const Eigen::RowVectorXf>(sampled, C) * proj_w.middleRows(c0, D).transpose() +
      inside * proj_b.segment(c0, D).transpose();
}

}  // namespace

RowMatrix msdeform_sample_proj_reference(const RowMatrix& input, const std::vector<LevelShape>& levels,
                                         int heads, int points, const RowMatrix& loc,
                                         const RowMatrix& weights, const RowMatrix& proj_w,
                                         const Vector& proj_b) {
  const MsDeformShape s = checked_shape(input.rows(), proj_w.rows(), levels, heads, points, loc, weights);
  if (proj_w.cols() != input.cols() || proj_b.size() != proj_w.rows())
    throw InputError("msdeform_sample_proj: value_proj is [" + std::to_string(proj_w.rows()) + ", " +
                     std::to_string(proj_w.cols()) + "] with a bias of " + std::to_string(proj_b.size()) +
                     " for an input of " + std::to_string(input.cols()) + " columns");
  const Eigen::Index C = input.cols();
  RowMatrix out(s.Lq, Eigen::Index(s.M) * s.D);
  parallel_for(s.Lq, 8.0 * s.Lq * s.M * (s.L * s.P + s.D) * C, [&](int64_t q0, int64_t q1) {
    std::vector<float> sampled(static_cast<size_t>(C));
    for (int64_t q = q0; q < q1; ++q)
      for (int m = 0; m < s.M; ++m) {
        std::fill(sampled.begin(), sampled.end(), 0.f);
        float inside = 0.f;  // the corner weights that fell inside a map: they carry the bias
        for_each_corner(s, loc, weights, q, m, [&](int64_t token, float weight) {
          add_scaled<0>(sampled.data(), input.data() + token * C, weight, int(C));
          inside += weight;
        });
        project_head(sampled.data(), inside, proj_w, proj_b, m, s.D, out.data() + q * out.cols() + m * s.D);
      }
  });
  return out;
}

bool msdeform_sample_proj_fits(int64_t channels, int64_t samples) {
  // C/4 vec4 texels and 4 corners (token, weight) of every sample of a head
  // in the 16 KiB of shared memory every device has.
  return channels % 4 == 0 && 16 * (channels / 4) + 32 * samples <= 16384;
}

bool msdeform_projects_after(int64_t queries, int heads, int64_t tokens, int64_t channels, int64_t samples) {
  if (!msdeform_sample_proj_fits(channels, samples)) return false;
  // Cost: value_proj's multiply-adds against the input floats the samples
  // gather (4 corners of C channels per sample and head). Measured on
  // lavapipe and on the CPU backend at ScaleHP's 1280-px shapes (`scalehp
  // bench ops`: msdeform_sample_proj against linear + msdeform_sample), a
  // gathered float costs as much as ~32 multiply-adds of a large GEMM on
  // both; on an input that stays in cache (the bundled model's 1020 x 64),
  // sampling first was as fast on lavapipe at a ratio of 8 and faster on the
  // CPU backend.
  const double macs = double(tokens) * double(channels) * double(channels);
  const double gathered = 4.0 * double(queries) * heads * double(samples) * double(channels);
  const bool cached = tokens * channels * 4 <= (int64_t(1) << 20);
  return macs >= (cached ? 4.0 : 32.0) * gathered;
}

RowMatrix msdeform_locations_reference(const RowMatrix& offsets, const RowMatrix& reference, int ref_dim,
                                       const std::vector<LevelShape>& levels, int heads, int points) {
  const int L = int(levels.size());
  if (ref_dim != 2 && ref_dim != 4) throw InputError("msdeform_attn: reference points must be 2-d or 4-d");
  if (reference.rows() != offsets.rows() || reference.cols() != Eigen::Index(L) * ref_dim)
    throw InputError("msdeform_attn: reference must be [Lq, L*" + std::to_string(ref_dim) + "]");
  if (offsets.cols() != Eigen::Index(heads) * L * points * 2)
    throw InputError("msdeform_attn: sampling offsets must be [Lq, M*L*P*2]");
  RowMatrix loc(offsets.rows(), offsets.cols());
  for (Eigen::Index q = 0; q < offsets.rows(); ++q)
    for (int m = 0; m < heads; ++m)
      for (int l = 0; l < L; ++l)
        for (int p = 0; p < points; ++p) {
          const Eigen::Index i = 2 * ((Eigen::Index(m) * L + l) * points + p);
          sample_location(&reference(q, l * ref_dim), ref_dim, &offsets(q, i), levels[size_t(l)], points,
                          &loc(q, i), &loc(q, i + 1));
        }
  return loc;
}

RowMatrix msdeform_softmax_reference(const RowMatrix& logits, int group) {
  if (group <= 0 || logits.cols() % group != 0)
    throw InputError("msdeform_attn: attention logits are not a whole number of L*P groups");
  RowMatrix out(logits.rows(), logits.cols());
  for (Eigen::Index q = 0; q < logits.rows(); ++q)
    for (Eigen::Index g = 0; g < logits.cols(); g += group) softmax_group(&logits(q, g), group, &out(q, g));
  return out;
}

RowMatrix msdeform_module_reference(const RowMatrix& query, const RowMatrix& reference, int ref_dim,
                                    const RowMatrix& input, const std::vector<LevelShape>& levels, int heads,
                                    int points, const MsDeformWeights& w) {
  const int L = int(levels.size());
  auto linear = [](const RowMatrix& x, const RowMatrix& weight, const Vector& bias) {
    if (x.cols() != weight.cols() || bias.size() != weight.rows())
      throw InputError("msdeform_attn: a projection's weight does not match its input width");
    RowMatrix y = x * weight.transpose();
    y.rowwise() += bias.transpose();
    return y;
  };
  const RowMatrix value = linear(input, w.value_proj_w, w.value_proj_b);
  const RowMatrix offsets = linear(query, w.sampling_offsets_w, w.sampling_offsets_b);
  const RowMatrix logits = linear(query, w.attention_weights_w, w.attention_weights_b);
  const RowMatrix loc = msdeform_locations_reference(offsets, reference, ref_dim, levels, heads, points);
  const RowMatrix attn = msdeform_softmax_reference(logits, L * points);
  const RowMatrix core = msdeform_attn_reference(value, levels, heads, points, loc, attn);
  return linear(core, w.output_proj_w, w.output_proj_b);
}

namespace {

// ---- op msdeform_attn: the core, SPEC §4's tensors ----
// value [S, M, D], shapes [L, 2] int32 (H, W), loc [Lq, M, L, P, 2], weights [Lq, M, L, P].
struct CoreDims {
  int64_t S, M, D, L, P, Lq;
};

CoreDims core_dims(const OpDef& def, const std::vector<Shape>& in) {
  if (in[0].size() != 3 || in[0][0] == 0) shape_error(def, 0, in[0], "[S, M, D]");
  if (in[1].size() != 2 || in[1][1] != 2 || in[1][0] == 0) shape_error(def, 1, in[1], "[L, 2]");
  CoreDims d{in[0][0], in[0][1], in[0][2], in[1][0], 0, 0};
  const Shape& loc = in[2];
  if (loc.size() != 5 || loc[1] != d.M || loc[2] != d.L || loc[4] != 2 || loc[0] == 0 || loc[3] == 0)
    shape_error(def, 2, loc, "[Lq, M, L, P, 2] with M=" + std::to_string(d.M) + ", L=" + std::to_string(d.L));
  d.Lq = loc[0];
  d.P = loc[3];
  if (in[3] != Shape{d.Lq, d.M, d.L, d.P}) shape_error(def, 3, in[3], "[Lq, M, L, P] like loc");
  return d;
}

std::vector<LevelShape> levels_of(const HostTensor& shapes) {
  if (shapes.dtype != DType::I32) throw InputError("msdeform_attn: shapes must be int32");
  std::vector<LevelShape> levels;
  for (int64_t l = 0; l < shapes.dim(0); ++l)
    levels.push_back({shapes.i32()[2 * l], shapes.i32()[2 * l + 1]});
  return levels;
}

// OpDef::check_value of the three ops, whose input 1 is the level shapes and input 0 has
// S rows: the kernels index value by the level shapes as given (shapes covering more tokens
// than S sampled past it; none positive gave zeros).
void check_level_shapes(size_t input, const HostTensor& v, const std::vector<Shape>& in, const Attrs&) {
  if (input == 1) level_starts(levels_of(v), in[0][0]);
}

// Tokens in an L-level pyramid on an H×W first level, each next level half
// the one before, rounded up (the backbone's stride-2 merges and the extra
// level's stride-2 convolution), and its levels when `hw` is given.
int64_t pyramid_tokens(int64_t H, int64_t W, int64_t L, int32_t* hw = nullptr) {
  int64_t n = 0;
  for (int64_t l = 0; l < L; ++l, H = (H + 1) / 2, W = (W + 1) / 2) {
    n += H * W;
    if (hw) hw[2 * l] = int32_t(H), hw[2 * l + 1] = int32_t(W);
  }
  return n;
}

// The levels of an image with exactly S tokens in L levels, if there is one
// whose first level has no side over 4 times the other: the nearest to a 4:3
// landscape image. Sampling locations are precise to an ulp of the map's side, so a
// 1×12751 level the split below can give (12751 is prime) puts samples of
// the two backends 1e-3 px apart, which no real image's levels do.
bool image_pyramid(HostTensor& shapes, int64_t S) {
  const int64_t L = shapes.dim(0);
  double best = INFINITY;
  int64_t bh = 0, bw = 0;
  for (int64_t H = 1; H * H <= 4 * S; ++H) {
    int64_t lo = 1, hi = 4 * H;  // W ≤ 4H
    while (lo < hi) {            // the least W whose pyramid holds S tokens or more
      const int64_t mid = (lo + hi) / 2;
      if (pyramid_tokens(H, mid, L) >= S)
        hi = mid;
      else
        lo = mid + 1;
    }
    if (lo * 4 < H || pyramid_tokens(H, lo, L) != S) continue;
    const double off = std::abs(std::log(double(lo) / double(H) * 0.75));
    if (off < best) best = off, bh = H, bw = lo;
  }
  if (!bh) return false;
  pyramid_tokens(bh, bw, L, shapes.i32());
  return true;
}

// Valid level shapes whose H·W sum to S: an image's (image_pyramid) if S is
// one, else awkward sizes: level l takes about half of what is left, the last
// one the rest; H is the largest divisor of the level's count not above its
// square root (1 for a prime count).
void random_levels(HostTensor& shapes, int64_t S, std::mt19937& rng) {
  const int64_t L = shapes.dim(0);
  if (S < L) throw InputError("msdeform_attn: S must be at least L to split into levels");
  if (image_pyramid(shapes, S)) return;
  int64_t left = S;
  for (int64_t l = 0; l < L; ++l) {
    int64_t n =
        l + 1 == L ? left : std::max<int64_t>(1, std::min(left - (L - l - 1), left / 2 + int64_t(rng() % 3)));
    int64_t h = 1;
    for (int64_t c = 1; c * c <= n; ++c)
      if (n % c == 0) h = c;
    shapes.i32()[2 * l] = int32_t(h);
    shapes.i32()[2 * l + 1] = int32_t(n / h);
    left -= n;
  }
}

struct MsDeformPush {
  int32_t Lq, M, L, P, S, ref_levels;
  int32_t loc_stride, weight_stride, weight_col;  // row strides; weight's first column
};

// One invocation per (query, head) covering all D channels. Measured on
// lavapipe at decoder and encoder shapes: one invocation per (query, head,
// 4 channels), which makes the corner reads contiguous across lanes, was 2-5x
// slower, because every lane then repeats the location and weight arithmetic;
// reading value as a storage buffer instead of RGBA32F texels was 2x slower.
Kernel& sampling_kernel(VulkanArgs& a, int64_t D, int64_t L, int64_t P, int mode) {
  if (D % 4 != 0)
    throw InputError("msdeform_attn: the Vulkan kernel needs a head dim D that is a multiple of 4, got " +
                     std::to_string(D));
  // One invocation per (query, head): the softmax over L·P, then per sample 2×2 corners of D/4 texels.
  check_loop_iterations(a.ctx, "msdeform_attn",
                        2.0 * L * P + L + double(L) * P * (3 + 4 * (D / 4 + 1)) + D / 2 + 16,
                        "L=" + std::to_string(L) + ", P=" + std::to_string(P) + ", D=" + std::to_string(D));
  return a.ctx.kernel({"msdeform_attn",
                       {Binding::texel_vec4(), Binding::storage_in(), Binding::storage_in(),
                        Binding::storage_in(), Binding::storage_in(), Binding::storage_out()},
                       sizeof(MsDeformPush),
                       {8u, uint32_t(D), uint32_t(mode)}});
}

OpDef make_msdeform_attn() {
  OpDef d;
  d.name = "msdeform_attn";
  d.check_value = check_level_shapes;
  d.summary =
      "multi-scale deformable attention core (SPEC 4): bilinear samples of value, weighted, head-major";
  d.inputs = {{"value", "S,M,D"},
              {"shapes", "L,2 (H,W)", DType::I32},
              {"loc", "Lq,M,L,P,2"},
              {"weights", "Lq,M,L,P"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs&) -> std::vector<Shape> {
    const CoreDims x = core_dims(get_op("msdeform_attn"), in);
    return {{x.Lq, x.M * x.D}};
  };
  d.cpu = [](CpuArgs& a) {
    const CoreDims x =
        core_dims(get_op("msdeform_attn"), {a.in[0]->shape, a.in[1]->shape, a.in[2]->shape, a.in[3]->shape});
    const RowMatrix out = msdeform_attn_reference(
        as_matrix(*a.in[0], x.S, x.M * x.D), levels_of(*a.in[1]), int(x.M), int(x.P),
        as_matrix(*a.in[2], x.Lq, x.M * x.L * x.P * 2), as_matrix(*a.in[3], x.Lq, x.M * x.L * x.P));
    store(*a.out[0], out);
  };
  d.vulkan = [](VulkanArgs& a) {
    const CoreDims x =
        core_dims(get_op("msdeform_attn"), {a.in[0].shape, a.in[1].shape, a.in[2].shape, a.in[3].shape});
    Kernel& k = sampling_kernel(a, x.D, x.L, x.P, 0);
    const int32_t samples = int32_t(x.M * x.L * x.P);
    MsDeformPush p{
        int32_t(x.Lq), int32_t(x.M), int32_t(x.L), int32_t(x.P), int32_t(x.S), 1, 2 * samples, samples, 0};
    const Grid g = flat_grid(x.Lq * x.M, 8);
    a.seq.dispatch(
        k, {a.in[0].range, a.in[1].range, a.in[2].range, a.in[3].range, a.in[2].range, a.out[0].range}, p,
        g.x, g.y, 1, a.label);
  };
  d.flops = [](const std::vector<Shape>& in, const Attrs&) {
    const CoreDims x = core_dims(get_op("msdeform_attn"), in);
    return 8.0 * double(x.Lq * x.M * x.L * x.P * x.D);  // 4 corners, a multiply-add each
  };
  // Valid level shapes; locations over [-0.1, 1.1] so that some samples fall
  // outside the map or on its border; weights in [0, 1].
  d.randomize = [](std::vector<HostTensor>& in, const Attrs&, std::mt19937& rng) {
    random_levels(in[1], in[0].dim(0), rng);
    std::uniform_real_distribution<float> u(-0.1f, 1.1f), w(0.f, 1.f);
    for (int64_t i = 0; i < in[2].numel(); ++i) in[2].f32()[i] = u(rng);
    for (int64_t i = 0; i < in[3].numel(); ++i) in[3].f32()[i] = w(rng);
  };
  // 1280×960 image: 4 levels, 25500 tokens; 8 heads × 32, 4 points.
  d.bench = {
      {"detector decoder, 900 queries", {{25500, 8, 32}, {4, 2}, {900, 8, 4, 4, 2}, {900, 8, 4, 4}}, {}},
      {"hand decoder, 43 tokens x K=4", {{25500, 8, 32}, {4, 2}, {172, 8, 4, 4, 2}, {172, 8, 4, 4}}, {}},
  };
  return d;
}

// ---- op msdeform_sample: the module's fused softmax + locations + sampling ----
// value [S, M·D] (value_proj's output), shapes [L, 2], offsets [Lq, M·L·P·2],
// logits [Lq, M·L·P], reference [Lq, R, 2|4] with R = 1 or L. Without logits,
// offsets is [Lq, M·L·P·3]: each row's offsets, then its logits (the output
// of one linear with sampling_offsets' and attention_weights' rows stacked).
struct SampleDims {
  int64_t S, M, D, L, P, Lq, R, ref_dim;
  bool packed;  // logits inside offsets
  // Row strides of offsets and logits, and the column where a logits row starts.
  int32_t off_stride() const { return int32_t(M * L * P * (packed ? 3 : 2)); }
  int32_t logit_stride() const { return int32_t(M * L * P * (packed ? 3 : 1)); }
  int32_t logit_col() const { return int32_t(packed ? M * L * P * 2 : 0); }
};

SampleDims sample_dims(const OpDef& def, const std::vector<Shape>& in, const Attrs& attrs) {
  const int64_t M = attrs.i("heads"), P = attrs.i("points");
  if (M <= 0 || P <= 0) throw InputError("msdeform_sample: heads and points must be positive");
  if (in[0].size() != 2 || in[0][1] % M != 0 || in[0][0] == 0)
    shape_error(def, 0, in[0], "[S, M*D] with M=" + std::to_string(M));
  if (in[1].size() != 2 || in[1][1] != 2 || in[1][0] == 0) shape_error(def, 1, in[1], "[L, 2]");
  const int64_t L = in[1][0];
  const Shape& ref = in[4];
  if (ref.size() != 3 || (ref[1] != 1 && ref[1] != L) || (ref[2] != 2 && ref[2] != 4) || ref[0] == 0)
    shape_error(def, 4, ref, "[Lq, L or 1, 2 or 4]");
  SampleDims d{in[0][0], M, in[0][1] / M, L, P, ref[0], ref[1], ref[2], in[3].empty()};
  if (d.packed) {
    if (in[2] != Shape{d.Lq, M * L * P * 3})
      shape_error(def, 2, in[2], "[Lq, M*L*P*3] (offsets, then logits, where logits is absent)");
  } else {
    if (in[2] != Shape{d.Lq, M * L * P * 2}) shape_error(def, 2, in[2], "[Lq, M*L*P*2]");
    if (in[3] != Shape{d.Lq, M * L * P}) shape_error(def, 3, in[3], "[Lq, M*L*P]");
  }
  return d;
}

// The CPU ops msdeform_sample and msdeform_sample_proj: per query (across
// the cores) and head, the softmax, the locations and the corners in one
// pass, without materializing [Lq, M·L·P·2] locations and [Lq, M·L·P] weights.
// make() gives each core a visitor; for every query q and head m it calls
// v.begin(q, m), v.corner(token, weight) for each corner inside a map, and
// v.end(q, m). Each step is the reference's own helper, so the ops equal the
// references on msdeform_locations_reference and msdeform_softmax_reference
// to the bit (tested).
template <class Make>
void visit_corners(const CpuArgs& a, const SampleDims& x, Make&& make) {
  const std::vector<LevelShape> levels = levels_of(*a.in[1]);
  const std::vector<int64_t> start = level_starts(levels, x.S);
  const int64_t LP = x.L * x.P;
  const float* offsets = a.in[2]->f32();
  const float* logits = x.packed ? offsets : a.in[3]->f32();
  const float* ref = a.in[4]->f32();
  parallel_for(x.Lq, 8.0 * double(x.Lq * x.M * LP * x.D), [&](int64_t q0, int64_t q1) {
    auto v = make();
    std::vector<float> w(static_cast<size_t>(LP));
    for (int64_t q = q0; q < q1; ++q) {
      const float* off = offsets + q * x.off_stride();
      const float* lg = logits + q * x.logit_stride() + x.logit_col();
      for (int64_t m = 0; m < x.M; ++m) {
        v.begin(q, m);
        softmax_group(lg + m * LP, int(LP), w.data());
        for (int64_t l = 0; l < x.L; ++l) {
          const float* r = ref + (q * x.R + (x.R == 1 ? 0 : l)) * x.ref_dim;
          const LevelShape& level = levels[size_t(l)];
          for (int64_t p = 0; p < x.P; ++p) {
            float sx, sy;
            sample_location(r, int(x.ref_dim), off + 2 * ((m * x.L + l) * x.P + p), level, int(x.P), &sx,
                            &sy);
            for_each_corner(sx, sy, w[size_t(l * x.P + p)], start[size_t(l)], level.H, level.W,
                            [&](int64_t token, float weight) { v.corner(token, weight); });
          }
        }
        v.end(q, m);
      }
    }
  });
}

// msdeform_sample: each corner adds its head's D value channels to the row.
template <int kD>
struct SampleVisitor {
  const float* value;
  float* out;
  int64_t C, D;
  float* head = nullptr;
  const float* column = nullptr;
  void begin(int64_t q, int64_t m) {
    head = out + q * C + m * D;
    std::fill_n(head, D, 0.f);
    column = value + m * D;
  }
  void corner(int64_t token, float weight) { add_scaled<kD>(head, column + token * C, weight, int(D)); }
  void end(int64_t, int64_t) {}
};

// msdeform_sample_proj: each corner adds the input's C channels, and the
// head's rows of value_proj apply to their sum.
struct SampleProjVisitor {
  const float* input;
  float* out;
  int64_t C, D, N;
  const RowMatrix& proj_w;
  const Vector& proj_b;
  std::vector<float> sampled = std::vector<float>(static_cast<size_t>(C));
  float inside = 0.f;
  void begin(int64_t, int64_t) {
    std::fill(sampled.begin(), sampled.end(), 0.f);
    inside = 0.f;
  }
  void corner(int64_t token, float weight) {
    add_scaled<0>(sampled.data(), input + token * C, weight, int(C));
    inside += weight;
  }
  void end(int64_t q, int64_t m) {
    project_head(sampled.data(), inside, proj_w, proj_b, m, D, out + q * N + m * D);
  }
};

// Valid levels; offsets of a few pixels / box fractions; random references
// inside the image, except for encoder self-attention (2-d references, one
// query per value token), where query q's reference is its own pixel centre
// on every level as in the encoder, so that timings see its memory locality.
void randomize_samples(std::vector<HostTensor>& in, const Attrs&, std::mt19937& rng) {
  random_levels(in[1], in[0].dim(0), rng);
  std::uniform_real_distribution<float> off(-3.f, 3.f), logit(-3.f, 3.f), pos(0.05f, 0.95f);
  for (int64_t i = 0; i < in[2].numel(); ++i) in[2].f32()[i] = off(rng);  // packed: the logits too
  if (!in[3].shape.empty())
    for (int64_t i = 0; i < in[3].numel(); ++i) in[3].f32()[i] = logit(rng);
  HostTensor& ref = in[4];
  const int64_t Lq = ref.dim(0), R = ref.dim(1), r = ref.dim(2);
  if (r == 2 && Lq == in[0].dim(0)) {
    int64_t q = 0;
    for (int64_t l = 0; l < in[1].dim(0); ++l) {
      const int32_t H = in[1].i32()[2 * l], W = in[1].i32()[2 * l + 1];
      for (int32_t y = 0; y < H; ++y)
        for (int32_t x = 0; x < W; ++x, ++q)
          for (int64_t k = 0; k < R; ++k) {
            ref.f32()[(q * R + k) * 2] = (x + 0.5f) / W;
            ref.f32()[(q * R + k) * 2 + 1] = (y + 0.5f) / H;
          }
    }
    return;
  }
  for (int64_t i = 0; i < ref.numel(); ++i) ref.f32()[i] = pos(rng) * (i % r >= 2 ? 0.5f : 1.f);
}

OpDef make_msdeform_sample() {
  OpDef d;
  d.name = "msdeform_sample";
  d.check_value = check_level_shapes;
  d.summary =
      "deformable attention inside the module: softmax over L*P, sampling locations from 2-d/4-d references, "
      "core";
  d.inputs = {{"value", "S,M*D"},
              {"shapes", "L,2 (H,W)", DType::I32},
              {"offsets", "Lq,M*L*P*2 (*3 without logits: offsets, then logits)"},
              {"logits", "Lq,M*L*P", DType::F32, true},
              {"reference", "Lq,L|1,2|4"}};
  d.attrs = {{"heads", "8", "M"}, {"points", "4", "P"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    const SampleDims x = sample_dims(get_op("msdeform_sample"), in, attrs);
    return {{x.Lq, x.M * x.D}};
  };
  d.cpu = [](CpuArgs& a) {
    const std::vector<Shape> shapes = input_shapes(a);
    const SampleDims x = sample_dims(get_op("msdeform_sample"), shapes, a.attrs);
    with_head_dim(int(x.D), [&](auto kD) {
      visit_corners(a, x, [&] {
        return SampleVisitor<decltype(kD)::value>{a.in[0]->f32(), a.out[0]->f32(), x.M * x.D, x.D};
      });
    });
  };
  d.vulkan = [](VulkanArgs& a) {
    const std::vector<Shape> shapes = input_shapes(a);
    const SampleDims x = sample_dims(get_op("msdeform_sample"), shapes, a.attrs);
    Kernel& k = sampling_kernel(a, x.D, x.L, x.P, x.ref_dim == 2 ? 1 : 2);
    MsDeformPush p{int32_t(x.Lq), int32_t(x.M),   int32_t(x.L),     int32_t(x.P), int32_t(x.S),
                   int32_t(x.R),  x.off_stride(), x.logit_stride(), x.logit_col()};
    const Grid g = flat_grid(x.Lq * x.M, 8);
    const BufferRange& logits = x.packed ? a.in[2].range : a.in[3].range;
    a.seq.dispatch(k, {a.in[0].range, a.in[1].range, a.in[2].range, logits, a.in[4].range, a.out[0].range}, p,
                   g.x, g.y, 1, a.label);
  };
  d.flops = [](const std::vector<Shape>& in, const Attrs& attrs) {
    const SampleDims x = sample_dims(get_op("msdeform_sample"), in, attrs);
    return 8.0 * double(x.Lq * x.M * x.L * x.P * x.D);
  };
  d.randomize = randomize_samples;
  // ScaleHP's shapes: d=256, 8 heads, 4 levels, 4 points. 1280×960 image: levels 120×160, 60×80, 30×40,
  // 15×20.
  const Shape s1280 = {19200 + 4800 + 1200 + 300, 256};
  d.bench = {
      {"encoder, 1280px tokens", {s1280, {4, 2}, {25500, 256}, {25500, 128}, {25500, 4, 2}}, {}},
      {"detector decoder, 900 queries", {s1280, {4, 2}, {900, 256}, {900, 128}, {900, 1, 4}}, {}},
      {"hand decoder, 43 tokens x K=4", {s1280, {4, 2}, {172, 256}, {172, 128}, {172, 1, 4}}, {}},
  };
  return d;
}

// ---- op msdeform_sample_proj: msdeform_sample on the module's input, value_proj after ----
// input [S, C], shapes, offsets, logits, reference as for msdeform_sample;
// weight [M·D, C] and bias [M·D] are value_proj's.
SampleDims proj_dims(const OpDef& def, const std::vector<Shape>& in, const Attrs& attrs) {
  const int64_t M = attrs.i("heads");
  if (in[0].size() != 2 || in[0][0] == 0 || in[0][1] == 0) shape_error(def, 0, in[0], "[S, C]");
  if (M <= 0) throw InputError("msdeform_sample_proj: heads must be positive");
  if (in[5].size() != 2 || in[5][1] != in[0][1] || in[5][0] == 0 || in[5][0] % M != 0)
    shape_error(def, 5, in[5], "[M*D, C] with M=" + std::to_string(M) + ", C=" + std::to_string(in[0][1]));
  if (in[6] != Shape{in[5][0]}) shape_error(def, 6, in[6], "[M*D] like weight's rows");
  std::vector<Shape> sample = in;
  sample[0] = {in[0][0], in[5][0]};  // the projected value msdeform_sample would read
  sample.resize(5);
  return sample_dims(def, sample, attrs);
}

struct ProjPush {
  int32_t Lq, M, L, P, S, ref_levels, D;
  int32_t off_stride, logit_stride, logit_col;
};

OpDef make_msdeform_sample_proj() {
  OpDef d;
  d.name = "msdeform_sample_proj";
  d.check_value = check_level_shapes;
  d.summary =
      "msdeform_sample on the module's input, each head's rows of value_proj applied after (few queries on a "
      "large memory)";
  d.inputs = {{"input", "S,C"},
              {"shapes", "L,2 (H,W)", DType::I32},
              {"offsets", "Lq,M*L*P*2 (*3 without logits: offsets, then logits)"},
              {"logits", "Lq,M*L*P", DType::F32, true},
              {"reference", "Lq,L|1,2|4"},
              {"weight", "M*D,C"},
              {"bias", "M*D"}};
  d.attrs = {{"heads", "8", "M"}, {"points", "4", "P"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    const SampleDims x = proj_dims(get_op("msdeform_sample_proj"), in, attrs);
    return {{x.Lq, x.M * x.D}};
  };
  d.cpu = [](CpuArgs& a) {
    const std::vector<Shape> shapes = input_shapes(a);
    const SampleDims x = proj_dims(get_op("msdeform_sample_proj"), shapes, a.attrs);
    const int64_t C = a.in[0]->dim(1), N = x.M * x.D;
    const RowMatrix proj_w = as_matrix(*a.in[5], N, C);
    const Vector proj_b = as_matrix(*a.in[6], N, 1);
    visit_corners(
        a, x, [&] { return SampleProjVisitor{a.in[0]->f32(), a.out[0]->f32(), C, x.D, N, proj_w, proj_b}; });
  };
  d.vulkan = [](VulkanArgs& a) {
    const std::vector<Shape> shapes = input_shapes(a);
    const SampleDims x = proj_dims(get_op("msdeform_sample_proj"), shapes, a.attrs);
    const int64_t C = a.in[0].dim(1), LP = x.L * x.P;
    if (!msdeform_sample_proj_fits(C, LP))
      throw InputError(
          "msdeform_sample_proj: the Vulkan kernel needs C a multiple of 4 and C/4 texels plus "
          "4 corners of L*P samples within 16 KiB of shared memory, got C=" +
          std::to_string(C) + ", L*P=" + std::to_string(LP));
    // One workgroup per (query, head): lanes over the C/4 texel columns and
    // the D outputs. One subgroup (8 lanes on lavapipe, where 8 took 10-20%
    // less time than 64 at C = 256), at most what the work spans.
    const int64_t span = std::max(C / 4, x.D);
    const int64_t sub = std::clamp<int64_t>(a.ctx.info().subgroup_size, 8, 64);
    const uint32_t wg = uint32_t(std::min<int64_t>(sub, (span + 7) / 8 * 8));
    // The softmax and level search over L·P, the gather (C/4 texels per lane, 4·L·P corners
    // each), then D outputs per lane of C/4 texels each.
    const double C4 = double(C / 4), per_lane_c = std::ceil(C4 / wg),
                 per_lane_d = std::ceil(double(x.D) / wg);
    check_loop_iterations(
        a.ctx, "msdeform_sample_proj",
        2.0 * LP + double(LP) * x.L + per_lane_c * (4 * LP + 2) + 4 * LP + per_lane_d * (C4 + 2) + 16,
        "C=" + std::to_string(C) + ", L*P=" + std::to_string(LP) + ", D=" + std::to_string(x.D));
    Kernel& k = a.ctx.kernel(
        {"msdeform_sample_proj",
         {Binding::texel_vec4(), Binding::storage_in(), Binding::storage_in(), Binding::storage_in(),
          Binding::storage_in(), Binding::texel_vec4(), Binding::storage_in(), Binding::storage_out()},
         sizeof(ProjPush),
         {wg, uint32_t(x.ref_dim == 2 ? 1 : 2), uint32_t(LP), uint32_t(C / 4)}});
    ProjPush p{int32_t(x.Lq), int32_t(x.M), int32_t(x.L),   int32_t(x.P),     int32_t(x.S),
               int32_t(x.R),  int32_t(x.D), x.off_stride(), x.logit_stride(), x.logit_col()};
    const BufferRange& logits = x.packed ? a.in[2].range : a.in[3].range;
    const Grid g = flat_grid(x.Lq * x.M, 1);
    a.seq.dispatch(k,
                   {a.in[0].range, a.in[1].range, a.in[2].range, logits, a.in[4].range, a.in[5].range,
                    a.in[6].range, a.out[0].range},
                   p, g.x, g.y, 1, a.label);
  };
  d.flops = [](const std::vector<Shape>& in, const Attrs& attrs) {
    const SampleDims x = proj_dims(get_op("msdeform_sample_proj"), in, attrs);
    const double C = double(in[0][1]);
    return 2.0 * double(x.Lq * x.M) * (4.0 * double(x.L * x.P) + double(x.D)) * C;
  };
  d.randomize = randomize_samples;
  // The hand decoder and the detector decoder of a 1280×960 image (ScaleHP's
  // d=256, 8 heads, 4 levels, 4 points), where the module samples its input.
  const Shape s1280 = {19200 + 4800 + 1200 + 300, 256};
  d.bench = {
      {"hand decoder, 43 tokens x K=4",
       {s1280, {4, 2}, {172, 256}, {172, 128}, {172, 1, 4}, {256, 256}, {256}},
       {},
       {"weight", "bias"}},
      {"detector decoder, 900 queries",
       {s1280, {4, 2}, {900, 256}, {900, 128}, {900, 1, 4}, {256, 256}, {256}},
       {},
       {"weight", "bias"}},
  };
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(msdeform_attn, make_msdeform_attn());
SCALEHP_REGISTER_OP(msdeform_sample, make_msdeform_sample());
SCALEHP_REGISTER_OP(msdeform_sample_proj, make_msdeform_sample_proj());

TensorId add_msdeform_module(Graph& g, TensorId query, TensorId reference, TensorId input, TensorId shapes,
                             const std::string& prefix, int heads, int points) {
  auto w = [&](const char* name) { return g.find(prefix + "." + name); };
  const TensorId offsets = g.add1("linear", {query, w("sampling_offsets.weight"), w("sampling_offsets.bias")},
                                  {}, prefix + ".offsets");
  const TensorId logits = g.add1(
      "linear", {query, w("attention_weights.weight"), w("attention_weights.bias")}, {}, prefix + ".logits");
  const Attrs attrs{{"heads", std::to_string(heads)}, {"points", std::to_string(points)}};
  const Shape& x = g.tensor(input).shape;
  const int64_t levels = g.tensor(shapes).shape[0];
  TensorId core;
  if (msdeform_projects_after(g.tensor(query).shape[0], heads, x[0], x[1], levels * points)) {
    core = g.add1("msdeform_sample_proj",
                  {input, shapes, offsets, logits, reference, w("value_proj.weight"), w("value_proj.bias")},
                  attrs, prefix + ".core");
  } else {
    const TensorId value =
        g.add1("linear", {input, w("value_proj.weight"), w("value_proj.bias")}, {}, prefix + ".value");
    core = g.add1("msdeform_sample", {value, shapes, offsets, logits, reference}, attrs, prefix + ".core");
  }
  return g.add1("linear", {core, w("output_proj.weight"), w("output_proj.bias")}, {}, prefix + ".out");
}

}  // namespace scalehp
