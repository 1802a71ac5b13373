#pragma once
// box_refine: one step of iterative box refinement,
//   ref' = sigmoid(delta + inverse_sigmoid(ref)) on the first r coordinates,
// the others kept (the hand decoder refines xy and keeps the instance's w, h).
// delta [N, r], r ∈ {1..4}; ref [N, 4] normalized (cx, cy, w, h); eps = 1e-3.
#include "eigen_types.h"

namespace scalehp {

RowMatrix box_refine_reference(const RowMatrix& delta, const RowMatrix& ref, float eps = 1e-3f);

}  // namespace scalehp
