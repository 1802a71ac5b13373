#pragma once
// attention: fused multi-head attention softmax(Q·Kᵀ·scale + mask)·V.
// q[Lq, H·D], k[Lk, H·D], v[Lk, H·D]; head h uses columns h·D … h·D+D−1 and the
// output [Lq, H·D] is head-major in the same way. scale = 1/√D. The optional
// additive mask is [Lq, Lk] (same for every head) or [H·Lq, Lk] (one block per
// head). A query whose every score is −∞ gets a zero output (not NaN).
#include "eigen_types.h"

namespace scalehp {

struct AttentionShape {
  int Lq, Lk, heads, head_dim;
  bool mask_per_head;  // meaningful only when a mask is given
};

// Checks q, k, v and the optional mask against `heads`; throws InputError.
AttentionShape attention_shape(const ConstRowsRef& q, const ConstRowsRef& k, const ConstRowsRef& v, int heads,
                               const RowMatrix* mask);

// Unfused reference: per head, S = Q_h·K_hᵀ·scale + mask, a row softmax, P·V_h.
// This is also the CPU backend's attention, which reads its inputs in place
// and writes `out` [Lq, H·D] (the heads across the cores).
void attention_reference(const ConstRowsRef& q, const ConstRowsRef& k, const ConstRowsRef& v, int heads,
                         const RowMatrix* mask, RowsRef out);
RowMatrix attention_reference(const RowMatrix& q, const RowMatrix& k, const RowMatrix& v, int heads,
                              const RowMatrix* mask = nullptr);

// Row softmax in place, with the all-−∞ row mapped to zeros (shared with the
// Swin window attention reference).
void softmax_rows_inplace(RowMatrix& s);

}  // namespace scalehp
