// linear: y = act(x · wᵀ + b) + residual, w in PyTorch [out,in] layout.
// act = none | relu | gelu (exact erf); the residual is added after the
// activation (the FFN's second linear carries the residual, the first the act).
#include <Eigen/Core>
#include <algorithm>
#include <cmath>

#include "bench_shapes.h"
#include "error.h"
#include "gelu.h"
#include "op.h"
#include "parallel.h"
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
  if (!b.empty() && (b.size() != 1 || b[0] != w[0]))
    shape_error(d, 2, b, "[N] = [" + std::to_string(w[0]) + "]");
  Shape y = {x[0], w[0]};
  if (!r.empty() && r != y) shape_error(d, 3, r, shape_str(y));
  return {y};
}

// Rows [row0, row0 + M) of y = act(x·wᵀ + b) + residual with w [N, K] at `w`
// and the bias (or nullptr) at `b`.
void linear_rows(CpuArgs& a, int64_t row0, int64_t M, const float* w, const float* b, int act) {
  const int64_t K = a.in[0]->dim(1), N = a.out[0]->dim(1);
  // Row blocks on every core; each block is a plain Eigen GEMM.
  parallel_for(M, 2.0 * M * N * K, [&](int64_t r0, int64_t r1) {
    r0 += row0, r1 += row0;
    const int64_t m = r1 - r0;
    CMap X(a.in[0]->f32() + r0 * K, m, K), W(w, N, K);
    Map Y(a.out[0]->f32() + r0 * N, m, N);
    Y.noalias() = X * W.transpose();
    if (b) Y.rowwise() += Eigen::Map<const Eigen::RowVectorXf>(b, N);
    if (act == 1) Y = Y.cwiseMax(0.f);
    if (act == 2) gelu(Y.data(), Y.data(), Y.size());  // Y's rows are contiguous
    if (a.in[3]) Y += CMap(a.in[3]->f32() + r0 * N, m, N);
  });
}

void reference(CpuArgs& a) {
  linear_rows(a, 0, a.in[0]->dim(0), a.in[1]->f32(), a.in[2] ? a.in[2]->f32() : nullptr,
              act_code(a.attrs.str("act")));
}

struct Push {
  int32_t M, N, K, act, flags;
  int32_t groups;
  alignas(16) int32_t tile_end[4];  // ivec4s in the push-constant block (std430): 16-byte aligned
  int32_t row0[4], rows[4];         // see shaders/linear.comp
};
static_assert(sizeof(Push) == 80, "Push must match shaders/linear.comp's push-constant block");
struct PackedPush {
  int32_t M, N, K, Np4;
};

// Register tiles, rows x columns per invocation, measured with
// `scalehp bench ops` on lavapipe (docs/DECISIONS.md has the figures).
constexpr int kTileM = 8, kTileN = 8;    // unpacked w (a runtime tensor)
constexpr int kPackM = 20, kPackN4 = 4;  // packed w: 20 x 16 outputs

uint32_t lanes(const Context& ctx) { return ctx.info().subgroup_size ? ctx.info().subgroup_size : 8; }
// Columns of the packed weight: N rounded up to whole vec4 texels (the shader
// clamps the lanes past the end, so no padding to the workgroup's span).
int64_t packed_columns(int64_t N) { return (N + 3) / 4 * 4; }
// Columns one workgroup of the packed shader covers: one panel of wp.
int64_t panel_columns(const Context& ctx) { return int64_t(lanes(ctx)) * kPackN4 * 4; }

// w [N,K] -> wp: w transposed into panels of panel_columns(ctx) columns, each
// panel stored k-major ([K, width], the last panel as wide as what is left
// of the Np = packed_columns(N) columns, zero-padded), one after the other.
// A workgroup then streams one contiguous block instead of a strided column
// band of a [K, Np] matrix. Only when K % 4 == 0 (the vec4 path); other K keep
// w as is and take the scalar shader.
HostTensor pack(const Context& ctx, size_t input, const HostTensor& w, const Attrs&) {
  if (input != 1 || w.rank() != 2 || w.dim(1) % 4 != 0) return {};
  const int64_t N = w.dim(0), K = w.dim(1), Np = packed_columns(N), P = panel_columns(ctx);
  HostTensor p({K, Np});
  p.fill(0.f);
  for (int64_t n = 0; n < N; ++n) {
    const int64_t panel = n / P, width = std::min(P, Np - panel * P);
    float* dst = p.f32() + panel * P * K + n % P;
    for (int64_t k = 0; k < K; ++k) dst[k * width] = w.f32()[n * K + k];
  }
  return p;
}

// The unpacked kernel's register tile for N columns: kTileM x kTileN, but
// where N is narrower than a workgroup's kTileN columns per lane (the folded
// fusion's 16 scores per token, the encoder's 4 text logits) as few columns
// per lane as cover N, and rows in their place, up to 64 outputs per lane.
// Measured on lavapipe (bench ops, 25500 rows, K 256): N = 16 took 20.8-22.3 ms
// at 8 x 8, 7.9 ms at 8 x 2, 6.8 ms at 32 x 2; N = 4 took 19.8 ms at 8 x 8,
// 6.1 ms at 8 x 1, 4.7-5.1 ms at 32 x 1.
struct Tile {
  int m, n;
};
Tile unpacked_tile(const Context& ctx, int64_t N) {
  const int64_t wg = lanes(ctx);
  const int n = int(std::clamp<int64_t>((N + wg - 1) / wg, 1, kTileN));
  return {n == kTileN ? kTileM : std::min(32, kTileM * kTileN / n), n};
}

// linear.comp for w as it is (a runtime tensor, or the rows of linear_groups).
Kernel& unpacked_kernel(VulkanArgs& a, int64_t K, Tile tile) {
  const bool vec4 = K % 4 == 0;
  // One loop pass per texel of K (per float where K % 4 != 0), plus the group search.
  check_loop_iterations(a.ctx, "linear", double(vec4 ? K / 4 : K) + 8, "K=" + std::to_string(K));
  const Binding t = vec4 ? Binding::texel_vec4() : Binding::texel_float();
  return a.ctx.kernel({"linear",
                       {t, t, Binding::texel_float(), Binding::texel_float(), Binding::storage_out()},
                       sizeof(Push),
                       {lanes(a.ctx), uint32_t(tile.m), uint32_t(tile.n), vec4 ? 1u : 0u}});
}

void record(VulkanArgs& a) {
  const DeviceTensor &x = a.in[0], &w = a.in[1], &b = a.in[2], &r = a.in[3], &y = a.out[0];
  const int64_t M = x.dim(0), K = x.dim(1), N = w.dim(0);
  const uint32_t wg = lanes(a.ctx);
  const int act = act_code(a.attrs.str("act"));
  const int flags = (b.present() ? 1 : 0) | (r.present() ? 2 : 0);
  // The packed layout exists only for K % 4 == 0 (pack), so its bindings are vec4.
  const Binding t = Binding::texel_vec4(), f = Binding::texel_float(), out = Binding::storage_out();
  if (w.packed) check_loop_iterations(a.ctx, "linear", double(K / 4) + 8, "K=" + std::to_string(K));
  const Tile tile = unpacked_tile(a.ctx, N);
  Kernel& k = w.packed
                  ? a.ctx.kernel({"linear_packed",
                                  {t, t, f, f, out},
                                  sizeof(PackedPush),
                                  {wg, uint32_t(kPackM), uint32_t(kPackN4), uint32_t(act), uint32_t(flags)}})
                  : unpacked_kernel(a, K, tile);
  const int64_t cols = w.packed ? panel_columns(a.ctx) : int64_t(wg) * tile.n;
  const int64_t rows = w.packed ? kPackM : tile.m;
  const uint32_t gx = uint32_t((N + cols - 1) / cols);
  // Row chunks keep the output (and x) bindings within maxStorageBufferRange.
  const int64_t chunk = rows_per_binding(a.ctx, std::max(N, K) * 4, 64);
  for (int64_t r0 = 0; r0 < M; r0 += chunk) {
    const int64_t m = std::min(chunk, M - r0);
    DeviceTensor xs = row_slice(x, r0, m), ys = row_slice(y, r0, m);
    DeviceTensor rs = r.present() ? row_slice(r, r0, m) : xs;
    std::vector<BufferRange> bind = {xs.range, w.range, b.present() ? b.range : w.range, rs.range, ys.range};
    const uint32_t gy = uint32_t((m + rows - 1) / rows);
    if (w.packed) {
      PackedPush p{int32_t(m), int32_t(N), int32_t(K), int32_t(packed_columns(N) / 4)};
      a.seq.dispatch(k, bind, p, gx, gy, 1, a.label);
    } else {
      Push p{int32_t(m), int32_t(N), int32_t(K), act, flags, 1, {int32_t(gy)}, {0}, {int32_t(m)}};
      a.seq.dispatch(k, bind, p, gx, gy, 1, a.label);
    }
  }
}

OpDef make_linear() {
  OpDef d;
  d.name = "linear";
  d.summary = "y = act(x·wᵀ + b) + residual (w in PyTorch [out,in] layout)";
  d.inputs = {
      {"x", "M,K"}, {"w", "N,K"}, {"b", "N", DType::F32, true}, {"residual", "M,N", DType::F32, true}};
  d.attrs = {{"act", "none", "none|relu|gelu (exact erf)"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) {
    return infer(*find_op("linear"), in, attrs);
  };
  d.cpu = reference;
  d.vulkan = record;
  d.pack = pack;
  d.flops = [](const std::vector<Shape>& in, const Attrs&) { return 2.0 * in[0][0] * in[0][1] * in[1][0]; };
  using namespace bench;  // kernels/bench_shapes.h
  for (int64_t m : {kTokens1280, kTokensSmall, kQueries, kHandTokens}) {
    const std::string tag = std::to_string(m) + " tokens";
    d.bench.push_back({tag + " d->d", {{m, kDim}, {kDim, kDim}, {kDim}}, {}, {"w", "b"}});
    d.bench.push_back(
        {tag + " d->ffn relu", {{m, kDim}, {kFfn, kDim}, {kFfn}}, {{"act", "relu"}}, {"w", "b"}});
    d.bench.push_back({tag + " ffn->d +res", {{m, kFfn}, {kDim, kFfn}, {kDim}, {m, kDim}}, {}, {"w", "b"}});
  }
  // The folded fusion block's per-image products (engine/detector.cpp): scores
  // against 4 heads x 4 text tokens, and the values back, w computed per image.
  const int64_t ht = 16;
  d.bench.push_back({"fusion scores 25500 x 16", {{kTokens1280, kDim}, {ht, kDim}, {ht}}, {}});
  d.bench.push_back({"encoder logits 25500 x 4 text", {{kTokens1280, kDim}, {4, kDim}}, {}});
  d.bench.push_back(
      {"fusion values 25500 16->d +res", {{kTokens1280, ht}, {kDim, ht}, {kDim}, {kTokens1280, kDim}}, {}});
  return d;
}

// ---- linear_groups: consecutive row groups, each with its own weight ----
// x [M, K], w [G·N, K] (group g's weight in rows g·N…), b [G·N], residual
// [M, N]; attribute rows = the G group sizes (1 to 4), which sum to M. The
// hand decoder's streams (scale token, 2D, 3D) in one dispatch.
std::vector<int64_t> group_rows(const Attrs& attrs) {
  return parse_row_groups("linear_groups", attrs.str("rows"));
}

std::vector<Shape> infer_groups(const OpDef& d, const std::vector<Shape>& in, const Attrs& attrs) {
  act_code(attrs.str("act"));
  const std::vector<int64_t> rows = group_rows(attrs);
  const int64_t G = int64_t(rows.size());
  const Shape &x = in[0], &w = in[1], &b = in[2], &r = in[3];
  int64_t M = 0;
  for (int64_t n : rows) M += n;
  if (x.size() != 2 || x[0] != M)
    shape_error(d, 0, x, "[M,K] with M=" + std::to_string(M) + " (the rows' sum)");
  if (w.size() != 2 || w[1] != x[1] || w[0] % G != 0)
    shape_error(d, 1, w, "[G*N,K] with G=" + std::to_string(G) + ", K=" + std::to_string(x[1]));
  if (!b.empty() && b != Shape{w[0]}) shape_error(d, 2, b, "[G*N] = [" + std::to_string(w[0]) + "]");
  Shape y = {M, w[0] / G};
  if (!r.empty() && r != y) shape_error(d, 3, r, shape_str(y));
  return {y};
}

void reference_groups(CpuArgs& a) {
  const std::vector<int64_t> rows = group_rows(a.attrs);
  const int64_t K = a.in[0]->dim(1), N = a.out[0]->dim(1);
  int64_t row0 = 0;
  for (size_t g = 0; g < rows.size(); ++g) {
    linear_rows(a, row0, rows[g], a.in[1]->f32() + int64_t(g) * N * K,
                a.in[2] ? a.in[2]->f32() + int64_t(g) * N : nullptr, act_code(a.attrs.str("act")));
    row0 += rows[g];
  }
}

void record_groups(VulkanArgs& a) {
  const DeviceTensor &x = a.in[0], &w = a.in[1], &b = a.in[2], &r = a.in[3], &y = a.out[0];
  const std::vector<int64_t> rows = group_rows(a.attrs);
  const int64_t M = x.dim(0), K = x.dim(1), N = y.dim(1);
  if (rows_per_binding(a.ctx, std::max(N, K) * 4, 1) < M)
    throw InputError("linear_groups: " + std::to_string(M) + " rows do not fit one storage-buffer binding");
  const Tile tile = unpacked_tile(a.ctx, N);
  Kernel& k = unpacked_kernel(a, K, tile);
  Push p{int32_t(M),
         int32_t(N),
         int32_t(K),
         act_code(a.attrs.str("act")),
         (b.present() ? 1 : 0) | (r.present() ? 2 : 0),
         int32_t(rows.size()),
         {},
         {},
         {}};
  int32_t tiles = 0, row0 = 0;
  for (size_t g = 0; g < rows.size(); ++g) {
    tiles += int32_t((rows[g] + tile.m - 1) / tile.m);
    p.tile_end[g] = tiles, p.row0[g] = row0, p.rows[g] = int32_t(rows[g]);
    row0 += int32_t(rows[g]);
  }
  const int64_t cols = int64_t(lanes(a.ctx)) * tile.n;
  a.seq.dispatch(
      k, {x.range, w.range, b.present() ? b.range : w.range, r.present() ? r.range : x.range, y.range}, p,
      uint32_t((N + cols - 1) / cols), uint32_t(tiles), 1, a.label);
}

OpDef make_linear_groups() {
  OpDef d;
  d.name = "linear_groups";
  d.summary = "linear on consecutive row groups, group g with rows g*N.. of w and b (one dispatch)";
  d.inputs = {
      {"x", "M,K"}, {"w", "G*N,K"}, {"b", "G*N", DType::F32, true}, {"residual", "M,N", DType::F32, true}};
  d.attrs = {{"act", "none", "none|relu|gelu (exact erf)"},
             {"rows", "", "the groups' row counts, e.g. 2,42,42"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) {
    return infer_groups(*find_op("linear_groups"), in, attrs);
  };
  d.cpu = reference_groups;
  d.vulkan = record_groups;
  d.flops = [](const std::vector<Shape>& in, const Attrs& attrs) {
    return 2.0 * in[0][0] * in[0][1] * (in[1][0] / int64_t(group_rows(attrs).size()));
  };
  // The hand decoder of 4 hands, ScaleHP's d = 256: scale tokens, 2D and 3D joints.
  const int64_t T = 4 + 2 * 4 * 21;
  d.bench = {{"hand streams d->d", {{T, 256}, {3 * 256, 256}, {3 * 256}}, {{"rows", "4,84,84"}}, {"w", "b"}},
             {"hand streams ffn->d +res",
              {{T, 2048}, {3 * 256, 2048}, {3 * 256}, {T, 256}},
              {{"rows", "4,84,84"}},
              {"w", "b"}}};
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(linear, make_linear());
SCALEHP_REGISTER_OP(linear_groups, make_linear_groups());

}  // namespace scalehp
