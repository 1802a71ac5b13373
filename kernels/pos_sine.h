#pragma once
// Sine position embeddings (SPEC §3, Grounding DINO).
//
// pos_sine2d: for an H×W feature map, token (i, j) gets
//   y = (i+1)/(H+1e-6)·2π, x = (j+1)/(W+1e-6)·2π   (the normalized cumsum form),
//   [pos_y, pos_x], each `feats` long with pos[2k] = sin(v/T^(2k/feats)),
//   pos[2k+1] = cos(v/T^(2k/feats)); T = 20 in Grounding DINO. Output [H·W, 2·feats].
// pos_sine_boxes: for references [N, 2] (x, y) or [N, 4] (cx, cy, w, h), each
//   coordinate v·2π embedded the same way with T = 10000, concatenated in the
//   order (y, x) or (y, x, w, h). Output [N, feats·dims].
#include "eigen_types.h"

namespace scalehp {

RowMatrix pos_sine2d_reference(int H, int W, int feats = 128, float temperature = 20.f);
RowMatrix pos_sine_boxes_reference(const RowMatrix& boxes, int feats = 128, float temperature = 10000.f);

}  // namespace scalehp
