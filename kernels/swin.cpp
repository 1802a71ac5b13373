// Swin helpers: Eigen references and Vulkan dispatch.
#include "swin.h"

#include <cmath>
#include <string>

#include "attention.h"
#include "error.h"

namespace scalehp {

SwinWindows swin_windows(int H, int W, int window) {
  if (H <= 0 || W <= 0 || window <= 0) throw InputError("swin: H, W and window must be positive");
  const int Hp = (H + window - 1) / window * window, Wp = (W + window - 1) / window * window;
  return {Hp, Wp, Hp / window, Wp / window, window};
}

namespace {

void check_map(const RowMatrix& x, int H, int W, const char* what) {
  if (x.rows() != Eigen::Index(H) * W)
    throw InputError(std::string(what) + ": x has " + std::to_string(x.rows()) + " tokens, expected H*W=" +
                     std::to_string(long(H) * W));
}

void check_shift(int shift, int window) {
  if (shift < 0 || shift >= window) throw InputError("swin: shift must be in [0, window)");
}

// Row of window token (w, t) in the shifted padded map → row in the padded map.
long padded_source(const SwinWindows& s, int w, int t, int shift) {
  const int wy = w / s.nWx, wx = w % s.nWx;
  const int i = wy * s.window + t / s.window, j = wx * s.window + t % s.window;
  const int si = (i + shift) % s.Hp, sj = (j + shift) % s.Wp;
  return long(si) * s.Wp + sj;
}

}  // namespace

RowMatrix swin_window_partition_reference(const RowMatrix& x, int H, int W, int window, int shift) {
  check_map(x, H, W, "swin_window_partition");
  check_shift(shift, window);
  const SwinWindows s = swin_windows(H, W, window);
  const int N = window * window;
  RowMatrix out = RowMatrix::Zero(Eigen::Index(s.count()) * N, x.cols());
  for (int w = 0; w < s.count(); ++w)
    for (int t = 0; t < N; ++t) {
      const long src = padded_source(s, w, t, shift);
      const int i = int(src / s.Wp), j = int(src % s.Wp);
      if (i < H && j < W) out.row(Eigen::Index(w) * N + t) = x.row(Eigen::Index(i) * W + j);
    }
  return out;
}

RowMatrix swin_window_reverse_reference(const RowMatrix& windows, int H, int W, int window, int shift) {
  check_shift(shift, window);
  const SwinWindows s = swin_windows(H, W, window);
  const int N = window * window;
  if (windows.rows() != Eigen::Index(s.count()) * N)
    throw InputError("swin_window_reverse: expected " + std::to_string(long(s.count()) * N) + " window tokens");
  RowMatrix out(Eigen::Index(H) * W, windows.cols());
  for (int w = 0; w < s.count(); ++w)
    for (int t = 0; t < N; ++t) {
      const long src = padded_source(s, w, t, shift);
      const int i = int(src / s.Wp), j = int(src % s.Wp);
      if (i < H && j < W) out.row(Eigen::Index(i) * W + j) = windows.row(Eigen::Index(w) * N + t);
    }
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
  const int N = window * window, nWx = Wp / window, nW = (Hp / window) * nWx;
  // Region of a padded-map row/column: [0, Hp−ws), [Hp−ws, Hp−shift), [Hp−shift, Hp).
  auto region = [&](int v, int size) { return v < size - window ? 0 : (v < size - shift ? 1 : 2); };
  RowMatrix mask(Eigen::Index(nW) * N, N);
  for (int w = 0; w < nW; ++w)
    for (int a = 0; a < N; ++a)
      for (int b = 0; b < N; ++b) {
        const int ia = (w / nWx) * window + a / window, ja = (w % nWx) * window + a % window;
        const int ib = (w / nWx) * window + b / window, jb = (w % nWx) * window + b % window;
        const int ra = region(ia, Hp) * 3 + region(ja, Wp), rb = region(ib, Hp) * 3 + region(jb, Wp);
        mask(Eigen::Index(w) * N + a, b) = (shift > 0 && ra != rb) ? -100.f : 0.f;
      }
  return mask;
}

RowMatrix swin_window_attention_reference(const RowMatrix& qkv, const RowMatrix& table, int heads, int H,
                                          int W, int window, int shift) {
  check_shift(shift, window);
  const SwinWindows s = swin_windows(H, W, window);
  const int N = window * window;
  if (heads <= 0 || qkv.cols() % (3 * heads) != 0)
    throw InputError("swin_window_attention: qkv must be [nW*N, 3*C] with C a multiple of heads");
  if (qkv.rows() != Eigen::Index(s.count()) * N)
    throw InputError("swin_window_attention: qkv must have nW*N=" + std::to_string(long(s.count()) * N) + " rows");
  if (table.cols() != heads) throw InputError("swin_window_attention: the bias table must have one column per head");
  const Eigen::Index C = qkv.cols() / 3, D = C / heads;
  const float scale = 1.0f / std::sqrt(float(D));
  const RowMatrix bias = swin_relative_bias_reference(table, window);
  const RowMatrix mask = swin_shift_mask_reference(s.Hp, s.Wp, window, shift);
  RowMatrix out(qkv.rows(), C);
  for (int w = 0; w < s.count(); ++w)
    for (int h = 0; h < heads; ++h) {
      const auto rows = qkv.middleRows(Eigen::Index(w) * N, N);
      RowMatrix scores = (rows.middleCols(h * D, D) * scale) * rows.middleCols(C + h * D, D).transpose();
      scores += bias.middleRows(Eigen::Index(h) * N, N) + mask.middleRows(Eigen::Index(w) * N, N);
      softmax_rows_inplace(scores);
      out.block(Eigen::Index(w) * N, h * D, N, D) = scores * rows.middleCols(2 * C + h * D, D);
    }
  return out;
}

RowMatrix swin_patch_merge_reference(const RowMatrix& x, int H, int W) {
  check_map(x, H, W, "swin_patch_merge");
  const int Ho = (H + 1) / 2, Wo = (W + 1) / 2;
  const Eigen::Index C = x.cols();
  static const int kPhase[4][2] = {{0, 0}, {1, 0}, {0, 1}, {1, 1}};  // (row, column) offsets
  RowMatrix out = RowMatrix::Zero(Eigen::Index(Ho) * Wo, 4 * C);
  for (int i = 0; i < Ho; ++i)
    for (int j = 0; j < Wo; ++j)
      for (int k = 0; k < 4; ++k) {
        const int si = 2 * i + kPhase[k][0], sj = 2 * j + kPhase[k][1];
        if (si < H && sj < W) out.block(Eigen::Index(i) * Wo + j, k * C, 1, C) = x.row(Eigen::Index(si) * W + sj);
      }
  return out;
}

}  // namespace scalehp
