#pragma once
// Swin Transformer helpers (SPEC §3, the official Swin / Grounding DINO code).
//
// Maps are token-major: x[H·W, C], token (i, j) at row i·W + j.
// - swin_window_partition: zero-pad to Hp×Wp (multiples of the window, pad at
//   the bottom/right), cyclic shift by −shift (token (i, j) of the shifted map
//   is token ((i+shift) mod Hp, (j+shift) mod Wp)), then cut into windows in
//   row-major window order, tokens row-major inside a window: [nW·ws², C].
// - swin_window_reverse: the inverse (paste windows, roll by +shift, crop).
// - swin_window_attention: multi-head attention inside each window on the
//   output of the qkv linear ([nW·N, 3C]: q | k | v, head-major inside each),
//   scale 1/√D, plus the relative position bias table[(dy+ws−1)·(2ws−1) +
//   (dx+ws−1), h] with (dy, dx) = query position − key position, plus (when
//   shift > 0) −100 between tokens of different regions of the padded map.
// - swin_patch_merge: pad H, W to even, then the concat of the 2×2 phases
//   x[0::2,0::2], x[1::2,0::2], x[0::2,1::2], x[1::2,1::2]: [⌈H/2⌉·⌈W/2⌉, 4C].
#include "eigen_types.h"

namespace scalehp {

struct SwinWindows {
  int Hp, Wp;  // padded map
  int nWy, nWx;
  int window;
  int count() const { return nWy * nWx; }
};
SwinWindows swin_windows(int H, int W, int window);

// The references read their inputs in place and write into `out` (the CPU
// ops pass their tensors); the forms that return a matrix are for tests.
void swin_window_partition_reference(const ConstRowsRef& x, int H, int W, int window, int shift, RowsRef out);
RowMatrix swin_window_partition_reference(const RowMatrix& x, int H, int W, int window, int shift);
void swin_window_reverse_reference(const ConstRowsRef& windows, int H, int W, int window, int shift,
                                   RowsRef out);
RowMatrix swin_window_reverse_reference(const RowMatrix& windows, int H, int W, int window, int shift);

// The bias that window attention adds: [heads·N, N] with N = ws².
RowMatrix swin_relative_bias_reference(const RowMatrix& table, int window);
// The shift mask of every window: [nW·N, N], 0 or −100.
RowMatrix swin_shift_mask_reference(int Hp, int Wp, int window, int shift);

// qkv: [nW·N, 3C]; table: [(2ws−1)², heads]. Returns [nW·N, C]. The shift
// mask is that of swin_shift_mask_reference, made one window at a time.
void swin_window_attention_reference(const ConstRowsRef& qkv, const RowMatrix& table, int heads, int H, int W,
                                     int window, int shift, RowsRef out);
RowMatrix swin_window_attention_reference(const RowMatrix& qkv, const RowMatrix& table, int heads, int H,
                                          int W, int window, int shift);

void swin_patch_merge_reference(const ConstRowsRef& x, int H, int W, RowsRef out);
RowMatrix swin_patch_merge_reference(const RowMatrix& x, int H, int W);

}  // namespace scalehp
