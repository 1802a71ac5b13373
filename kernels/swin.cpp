// Swin helpers: Eigen references and Vulkan dispatch.
#include "swin.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include "attention.h"
#include "dispatch_grid.h"
#include "error.h"
#include "op.h"
#include "parallel.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {

SwinWindows swin_windows(int H, int W, int window) {
  if (H <= 0 || W <= 0 || window <= 0) throw InputError("swin: H, W and window must be positive");
  // In 64 bits: the padded map's sides and token count must fit an int, as
  // every index the references and shaders compute is one.
  const int64_t Hp = (int64_t(H) + window - 1) / window * window,
                Wp = (int64_t(W) + window - 1) / window * window;
  if (Hp * Wp > std::numeric_limits<int>::max())
    throw InputError("swin: H=" + std::to_string(H) + ", W=" + std::to_string(W) +
                     " padded to whole windows of " + std::to_string(window) + " is " + std::to_string(Hp) +
                     "x" + std::to_string(Wp) + " tokens, more than 2^31-1");
  return {int(Hp), int(Wp), int(Hp / window), int(Wp / window), window};
}

namespace {

void check_map(const ConstRowsRef& x, int H, int W, const char* what) {
  if (x.rows() != Eigen::Index(H) * W)
    throw InputError(std::string(what) + ": x has " + std::to_string(x.rows()) +
                     " tokens, expected H*W=" + std::to_string(long(H) * W));
}

void check_out(const RowsRef& out, int64_t rows, int64_t cols, const char* what) {
  if (out.rows() != rows || out.cols() != cols)
    throw InputError(std::string(what) + ": the output must be [" + std::to_string(rows) + ", " +
                     std::to_string(cols) + "]");
}

void check_shift(int shift, int window) {
  if (shift < 0 || shift >= window) throw InputError("swin: shift must be in [0, window)");
}

// The shift mask of window w of the padded Hp×Wp map into `mask` [N, N]:
// −100 between two of its tokens in different regions of the rolled map (per
// axis [0, size−ws), [size−ws, size−shift), [size−shift, size)), else 0; all
// 0 without a shift.
void window_shift_mask(int w, int Hp, int Wp, int window, int shift, RowsRef mask) {
  const int N = window * window, nWx = Wp / window;
  auto region = [&](int v, int size) { return v < size - window ? 0 : (v < size - shift ? 1 : 2); };
  std::vector<int> label(static_cast<size_t>(N));
  for (int a = 0; a < N; ++a)
    label[size_t(a)] =
        region((w / nWx) * window + a / window, Hp) * 3 + region((w % nWx) * window + a % window, Wp);
  for (int a = 0; a < N; ++a)
    for (int b = 0; b < N; ++b)
      mask(a, b) = (shift > 0 && label[size_t(a)] != label[size_t(b)]) ? -100.f : 0.f;
}

// Row of window token (w, t) in the shifted padded map → row in the padded map.
long padded_source(const SwinWindows& s, int w, int t, int shift) {
  const int wy = w / s.nWx, wx = w % s.nWx;
  const int i = wy * s.window + t / s.window, j = wx * s.window + t % s.window;
  const int si = (i + shift) % s.Hp, sj = (j + shift) % s.Wp;
  return long(si) * s.Wp + sj;
}

}  // namespace

void swin_window_partition_reference(const ConstRowsRef& x, int H, int W, int window, int shift,
                                     RowsRef out) {
  check_map(x, H, W, "swin_window_partition");
  check_shift(shift, window);
  const SwinWindows s = swin_windows(H, W, window);
  const int N = window * window;
  check_out(out, int64_t(s.count()) * N, x.cols(), "swin_window_partition");
  for (int w = 0; w < s.count(); ++w)
    for (int t = 0; t < N; ++t) {
      const long src = padded_source(s, w, t, shift);
      const int i = int(src / s.Wp), j = int(src % s.Wp);
      if (i < H && j < W) out.row(Eigen::Index(w) * N + t) = x.row(Eigen::Index(i) * W + j);
      else
        out.row(Eigen::Index(w) * N + t).setZero();
    }
}

RowMatrix swin_window_partition_reference(const RowMatrix& x, int H, int W, int window, int shift) {
  const SwinWindows s = swin_windows(H, W, window);
  RowMatrix out(Eigen::Index(s.count()) * window * window, x.cols());
  swin_window_partition_reference(x, H, W, window, shift, out);
  return out;
}

void swin_window_reverse_reference(const ConstRowsRef& windows, int H, int W, int window, int shift,
                                   RowsRef out) {
  check_shift(shift, window);
  const SwinWindows s = swin_windows(H, W, window);
  const int N = window * window;
  if (windows.rows() != Eigen::Index(s.count()) * N)
    throw InputError("swin_window_reverse: expected " + std::to_string(long(s.count()) * N) +
                     " window tokens");
  check_out(out, int64_t(H) * W, windows.cols(), "swin_window_reverse");
  for (int w = 0; w < s.count(); ++w)
    for (int t = 0; t < N; ++t) {
      const long src = padded_source(s, w, t, shift);
      const int i = int(src / s.Wp), j = int(src % s.Wp);
      if (i < H && j < W) out.row(Eigen::Index(i) * W + j) = windows.row(Eigen::Index(w) * N + t);
    }
}

RowMatrix swin_window_reverse_reference(const RowMatrix& windows, int H, int W, int window, int shift) {
  RowMatrix out(Eigen::Index(H) * W, windows.cols());
  swin_window_reverse_reference(windows, H, W, window, shift, out);
  return out;
}

RowMatrix swin_relative_bias_reference(const RowMatrix& table, int window) {
  const int side = 2 * window - 1, N = window * window, heads = int(table.cols());
  if (table.rows() != Eigen::Index(side) * side)
    throw InputError("swin: the relative position bias table must have (2*window-1)^2 rows");
  RowMatrix bias(Eigen::Index(heads) * N, N);
  for (int h = 0; h < heads; ++h)
    for (int a = 0; a < N; ++a)
      for (int b = 0; b < N; ++b) {
        const int dy = a / window - b / window, dx = a % window - b % window;
        bias(Eigen::Index(h) * N + a, b) = table((dy + window - 1) * side + (dx + window - 1), h);
      }
  return bias;
}

RowMatrix swin_shift_mask_reference(int Hp, int Wp, int window, int shift) {
  const int N = window * window, nW = (Hp / window) * (Wp / window);
  RowMatrix mask(Eigen::Index(nW) * N, N);
  for (int w = 0; w < nW; ++w)
    window_shift_mask(w, Hp, Wp, window, shift, mask.middleRows(Eigen::Index(w) * N, N));
  return mask;
}

void swin_window_attention_reference(const ConstRowsRef& qkv, const RowMatrix& table, int heads, int H, int W,
                                     int window, int shift, RowsRef out) {
  check_shift(shift, window);
  const SwinWindows s = swin_windows(H, W, window);
  const int N = window * window;
  if (heads <= 0 || qkv.cols() % (3 * heads) != 0)
    throw InputError("swin_window_attention: qkv must be [nW*N, 3*C] with C a multiple of heads");
  if (qkv.rows() != Eigen::Index(s.count()) * N)
    throw InputError("swin_window_attention: qkv must have nW*N=" + std::to_string(long(s.count()) * N) +
                     " rows");
  if (table.cols() != heads)
    throw InputError("swin_window_attention: the bias table must have one column per head");
  // Each core scores one N x N window at a time (and holds its shift mask): past 2^26 floats
  // (256 MiB) each, that is refused here rather than left to fail as an allocation.
  constexpr int64_t kMaxScores = int64_t(1) << 26;
  if (int64_t(N) * N > kMaxScores)
    throw InputError("swin_window_attention: window " + std::to_string(window) + " scores " +
                     std::to_string(N) + "x" + std::to_string(N) +
                     " tokens at once, more than the CPU reference's 2^26");
  const Eigen::Index C = qkv.cols() / 3, D = C / heads;
  check_out(out, qkv.rows(), C, "swin_window_attention");
  const float scale = 1.0f / std::sqrt(float(D));
  // Windows on every core: each writes only its own rows. The shift mask of
  // swin_shift_mask_reference is made one window at a time; unshifted windows
  // have none (it would be all zeros: adding it changes nothing). The bias of
  // swin_relative_bias_reference is made for a group of heads at a time, at
  // most 2^24 floats (64 MiB) of it: made for all heads at once it was 17 GB
  // at window 64 with 256 heads, which a configuration may have. The model's
  // windows (7, up to 24 heads) are one group: the loop as it was.
  constexpr int64_t kMaxBias = int64_t(1) << 24;
  const int group = int(std::clamp<int64_t>(kMaxBias / (int64_t(N) * N), 1, heads));
  for (int h0 = 0; h0 < heads; h0 += group) {
    const int h1 = std::min(heads, h0 + group);
    const RowMatrix bias = swin_relative_bias_reference(table.middleCols(h0, h1 - h0), window);
    parallel_for(s.count(), 4.0 * s.count() * (h1 - h0) * N * N * D, [&](int64_t w0, int64_t w1) {
      RowMatrix mask(N, N);
      for (int64_t w = w0; w < w1; ++w) {
        if (shift > 0) window_shift_mask(int(w), s.Hp, s.Wp, window, shift, mask);
        const auto rows = qkv.middleRows(Eigen::Index(w) * N, N);
        for (int h = h0; h < h1; ++h) {
          RowMatrix scores = (rows.middleCols(h * D, D) * scale) * rows.middleCols(C + h * D, D).transpose();
          scores += bias.middleRows(Eigen::Index(h - h0) * N, N);
          if (shift > 0) scores += mask;
          softmax_rows_inplace(scores);
          out.block(Eigen::Index(w) * N, h * D, N, D) = scores * rows.middleCols(2 * C + h * D, D);
        }
      }
    });
  }
}

RowMatrix swin_window_attention_reference(const RowMatrix& qkv, const RowMatrix& table, int heads, int H,
                                          int W, int window, int shift) {
  RowMatrix out(qkv.rows(), heads > 0 ? qkv.cols() / 3 : 0);
  swin_window_attention_reference(qkv, table, heads, H, W, window, shift, out);
  return out;
}

void swin_patch_merge_reference(const ConstRowsRef& x, int H, int W, RowsRef out) {
  check_map(x, H, W, "swin_patch_merge");
  const int Ho = (H + 1) / 2, Wo = (W + 1) / 2;
  const Eigen::Index C = x.cols();
  check_out(out, int64_t(Ho) * Wo, 4 * C, "swin_patch_merge");
  static const int kPhase[4][2] = {{0, 0}, {1, 0}, {0, 1}, {1, 1}};  // (row, column) offsets
  for (int i = 0; i < Ho; ++i)
    for (int j = 0; j < Wo; ++j)
      for (int k = 0; k < 4; ++k) {
        const int si = 2 * i + kPhase[k][0], sj = 2 * j + kPhase[k][1];
        auto part = out.block(Eigen::Index(i) * Wo + j, k * C, 1, C);
        if (si < H && sj < W)
          part = x.row(Eigen::Index(si) * W + sj);
        else
          part.setZero();
      }
}

RowMatrix swin_patch_merge_reference(const RowMatrix& x, int H, int W) {
  RowMatrix out(Eigen::Index((H + 1) / 2) * ((W + 1) / 2), 4 * x.cols());
  swin_patch_merge_reference(x, H, W, out);
  return out;
}

namespace {

// Common attributes: the map's H and W (tensors are token-major [H·W, C]),
// the window size and the cyclic shift.
struct MapAttrs {
  int H, W, window, shift;
};

MapAttrs map_attrs(const Attrs& a) {
  MapAttrs m{int(a.i("H")), int(a.i("W")), int(a.i("window")), int(a.i("shift"))};
  swin_windows(m.H, m.W, m.window);  // validates
  check_shift(m.shift, m.window);
  return m;
}

std::vector<AttrSpec> window_attrs() {
  return {{"H", "", "map height"},
          {"W", "", "map width"},
          {"window", "7", "window size ws"},
          {"shift", "0", "cyclic shift (0 or ws/2)"}};
}

void need_vec4(const std::string& op, int64_t C) {
  if (C % 4 != 0)
    throw InputError(op + ": the Vulkan kernel needs a channel count that is a multiple of 4, got " +
                     std::to_string(C));
}

struct WindowPush {
  int32_t H, W, C4, ws, shift, Hp, Wp;
};

void window_gather(VulkanArgs& a, const char* shader, int64_t out_rows) {
  const MapAttrs m = map_attrs(a.attrs);
  const SwinWindows s = swin_windows(m.H, m.W, m.window);
  const int64_t C = a.in[0].dim(1);
  need_vec4(shader, C);
  Kernel& k =
      a.ctx.kernel({shader, {Binding::storage_in(), Binding::storage_out()}, sizeof(WindowPush), {64u}});
  WindowPush p{m.H, m.W, int32_t(C / 4), m.window, m.shift, s.Hp, s.Wp};
  const Grid g = flat_grid(out_rows * C / 4, 64);
  a.seq.dispatch(k, {a.in[0].range, a.out[0].range}, p, g.x, g.y, 1, a.label);
}

OpDef make_partition() {
  OpDef d;
  d.name = "swin_window_partition";
  d.summary = "Swin: zero-pad to whole windows, roll by -shift, cut into ws x ws windows (row-major)";
  d.inputs = {{"x", "H*W,C"}};
  d.attrs = window_attrs();
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    const MapAttrs m = map_attrs(attrs);
    if (in[0].size() != 2 || in[0][0] != int64_t(m.H) * m.W)
      shape_error(get_op("swin_window_partition"), 0, in[0],
                  "[H*W, C] = [" + std::to_string(int64_t(m.H) * m.W) + ", C]");
    const SwinWindows s = swin_windows(m.H, m.W, m.window);
    return {{int64_t(s.count()) * m.window * m.window, in[0][1]}};
  };
  d.cpu = [](CpuArgs& a) {
    const MapAttrs m = map_attrs(a.attrs);
    const HostTensor& x = *a.in[0];
    swin_window_partition_reference(as_matrix(x, x.dim(0), x.dim(1)), m.H, m.W, m.window, m.shift,
                                    as_output(*a.out[0], a.out[0]->dim(0), a.out[0]->dim(1)));
  };
  d.vulkan = [](VulkanArgs& a) { window_gather(a, "swin_window_partition", a.out[0].dim(0)); };
  d.bench = {
      {"stage 1, 1280px (240x320x96)", {{240 * 320, 96}}, {{"H", "240"}, {"W", "320"}, {"shift", "3"}}}};
  return d;
}

OpDef make_reverse() {
  OpDef d;
  d.name = "swin_window_reverse";
  d.summary = "Swin: paste ws x ws windows back, roll by +shift, crop the padding";
  d.inputs = {{"windows", "nW*ws*ws,C"}};
  d.attrs = window_attrs();
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    const MapAttrs m = map_attrs(attrs);
    const SwinWindows s = swin_windows(m.H, m.W, m.window);
    const int64_t rows = int64_t(s.count()) * m.window * m.window;
    if (in[0].size() != 2 || in[0][0] != rows)
      shape_error(get_op("swin_window_reverse"), 0, in[0],
                  "[nW*ws*ws, C] = [" + std::to_string(rows) + ", C]");
    return {{int64_t(m.H) * m.W, in[0][1]}};
  };
  d.cpu = [](CpuArgs& a) {
    const MapAttrs m = map_attrs(a.attrs);
    const HostTensor& x = *a.in[0];
    swin_window_reverse_reference(as_matrix(x, x.dim(0), x.dim(1)), m.H, m.W, m.window, m.shift,
                                  as_output(*a.out[0], a.out[0]->dim(0), a.out[0]->dim(1)));
  };
  d.vulkan = [](VulkanArgs& a) { window_gather(a, "swin_window_reverse", a.out[0].dim(0)); };
  d.bench = {
      {"stage 1, 1280px (240x320x96)", {{35 * 46 * 49, 96}}, {{"H", "240"}, {"W", "320"}, {"shift", "3"}}}};
  return d;
}

struct WindowAttentionPush {
  int32_t windows, heads, ws, shift, Hp, Wp;
  float scale;
};

OpDef make_window_attention() {
  OpDef d;
  d.name = "swin_window_attention";
  d.summary = "Swin window attention on qkv: scale, relative position bias, -100 shift mask, softmax, v";
  d.inputs = {{"qkv", "nW*ws*ws,3*C"}, {"table", "(2ws-1)^2,heads"}};
  d.attrs = window_attrs();
  d.attrs.push_back({"heads", "", "number of heads"});
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    const OpDef& def = get_op("swin_window_attention");
    const MapAttrs m = map_attrs(attrs);
    const int64_t heads = attrs.i("heads");
    const SwinWindows s = swin_windows(m.H, m.W, m.window);
    const int64_t rows = int64_t(s.count()) * m.window * m.window, side = 2 * m.window - 1;
    if (heads <= 0) throw InputError("swin_window_attention: heads must be positive");
    if (in[0].size() != 2 || in[0][0] != rows || in[0][1] % (3 * heads) != 0)
      shape_error(def, 0, in[0],
                  "[nW*ws*ws, 3*C] = [" + std::to_string(rows) + ", 3*C], C a multiple of heads");
    if (in[1] != Shape{side * side, heads}) shape_error(def, 1, in[1], "[(2ws-1)^2, heads]");
    return {{rows, in[0][1] / 3}};
  };
  d.cpu = [](CpuArgs& a) {
    const MapAttrs m = map_attrs(a.attrs);
    const HostTensor &qkv = *a.in[0], &table = *a.in[1];
    swin_window_attention_reference(as_matrix(qkv, qkv.dim(0), qkv.dim(1)),
                                    as_matrix(table, table.dim(0), table.dim(1)), int(a.attrs.i("heads")),
                                    m.H, m.W, m.window, m.shift,
                                    as_output(*a.out[0], a.out[0]->dim(0), a.out[0]->dim(1)));
  };
  d.vulkan = [](VulkanArgs& a) {
    const MapAttrs m = map_attrs(a.attrs);
    const SwinWindows s = swin_windows(m.H, m.W, m.window);
    const int64_t heads = a.attrs.i("heads"), C = a.in[0].dim(1) / 3, D = C / heads;
    if (m.window > 7)
      throw InputError("swin_window_attention: the Vulkan kernel supports windows up to 7, got " +
                       std::to_string(m.window));
    if (D % 4 != 0)
      throw InputError(
          "swin_window_attention: the Vulkan kernel needs a head dim that is a multiple of 4, got " +
          std::to_string(D));
    // 7 queries per invocation: a 7×7 window is 7 invocations per (window, head).
    const int qpi = 7, N = m.window * m.window, blocks = (N + qpi - 1) / qpi;
    // The bias table, the queries' D/4 texels, then per block of 4 keys two loops over D/4.
    const int64_t side = 2 * m.window - 1, D4 = D / 4;
    check_loop_iterations(
        a.ctx, "swin_window_attention",
        double(side * side) + 2.0 * qpi * (D4 + 1) + double((N + 3) / 4) * (2 + 2 * (D4 + 1)) + 16,
        "head dim " + std::to_string(D));
    Kernel& k = a.ctx.kernel({"swin_window_attention",
                              {Binding::texel_vec4(), Binding::texel_float(), Binding::storage_out()},
                              sizeof(WindowAttentionPush),
                              {8u, uint32_t(D), uint32_t(qpi)}});
    WindowAttentionPush p{
        s.count(), int32_t(heads), m.window, m.shift, s.Hp, s.Wp, float(1.0 / std::sqrt(double(D)))};
    a.seq.dispatch(k, {a.in[0].range, a.in[1].range, a.out[0].range}, p,
                   uint32_t(s.count()) * ceil_div(blocks, 8), uint32_t(heads), 1, a.label);
  };
  d.flops = [](const std::vector<Shape>& in, const Attrs& attrs) {
    const int64_t ws = attrs.i("window");
    return 4.0 * double(in[0][0]) * double(ws * ws) * double(in[0][1] / 3);
  };
  d.bench = {{"stage 1, 1280px: 35x46 windows, 3 heads",
              {{35 * 46 * 49, 288}, {169, 3}},
              {{"H", "240"}, {"W", "320"}, {"shift", "3"}, {"heads", "3"}}}};
  return d;
}

OpDef make_patch_merge() {
  OpDef d;
  d.name = "swin_patch_merge";
  d.summary =
      "Swin patch merging gather: concat of the 2x2 phases (0,0),(1,0),(0,1),(1,1), odd sizes zero-padded";
  d.inputs = {{"x", "H*W,C"}};
  d.attrs = {{"H", "", "map height"}, {"W", "", "map width"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    const int64_t H = attrs.i("H"), W = attrs.i("W");
    if (H <= 0 || W <= 0) throw InputError("swin_patch_merge: H and W must be positive");
    if (in[0].size() != 2 || in[0][0] != H * W)
      shape_error(get_op("swin_patch_merge"), 0, in[0], "[H*W, C] = [" + std::to_string(H * W) + ", C]");
    return {{((H + 1) / 2) * ((W + 1) / 2), 4 * in[0][1]}};
  };
  d.cpu = [](CpuArgs& a) {
    const HostTensor& x = *a.in[0];
    swin_patch_merge_reference(as_matrix(x, x.dim(0), x.dim(1)), int(a.attrs.i("H")), int(a.attrs.i("W")),
                               as_output(*a.out[0], a.out[0]->dim(0), a.out[0]->dim(1)));
  };
  d.vulkan = [](VulkanArgs& a) {
    const int64_t C = a.in[0].dim(1);
    need_vec4("swin_patch_merge", C);
    struct Push {
      int32_t H, W, C4;
    } p{int32_t(a.attrs.i("H")), int32_t(a.attrs.i("W")), int32_t(C / 4)};
    Kernel& k = a.ctx.kernel(
        {"swin_patch_merge", {Binding::storage_in(), Binding::storage_out()}, sizeof(Push), {64u}});
    const Grid g = flat_grid(a.out[0].numel() / 4, 64);
    a.seq.dispatch(k, {a.in[0].range, a.out[0].range}, p, g.x, g.y, 1, a.label);
  };
  d.bench = {{"stage 1 -> 2, 1280px", {{240 * 320, 96}}, {{"H", "240"}, {"W", "320"}}}};
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(swin_window_partition, make_partition());
SCALEHP_REGISTER_OP(swin_window_reverse, make_reverse());
SCALEHP_REGISTER_OP(swin_window_attention, make_window_attention());
SCALEHP_REGISTER_OP(swin_patch_merge, make_patch_merge());

}  // namespace scalehp
