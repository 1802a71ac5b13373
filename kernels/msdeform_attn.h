#pragma once
// msdeform_attn: multi-scale deformable attention (SPEC §4, Deformable DETR).
//
// Core: value[S, M, D] (S = tokens of all levels, level-major; stored as
// [S, M·D]), level shapes (H_l, W_l), sampling locations [Lq, M, L, P, 2] as
// normalized (x, y), attention weights [Lq, M, L, P] → output [Lq, M·D],
// head-major. Bilinear sampling with zero padding and align_corners=False:
// h = y·H_l − 0.5, w = x·W_l − 0.5; a sample counts only when h > −1, w > −1,
// h < H_l, w < W_l; corners outside the map contribute 0.
//
// Module: value_proj, sampling_offsets, attention_weights (softmax over the
// L·P samples of each head) and output_proj around the core, with 2-d
// reference points (ref + offset / (W_l, H_l)) or 4-d reference boxes
// (ref_xy + offset / P · ref_wh · 0.5).
#include <cstdint>
#include <string>
#include <vector>

#include "eigen_types.h"
#include "graph.h"

namespace scalehp {

struct LevelShape {
  int H, W;
};

struct MsDeformShape {
  int S, M, D, L, P, Lq;
  std::vector<LevelShape> levels;
  std::vector<int> level_start;  // first token of each level in value
};

// Checks value [S, M·D] against the level shapes (Σ H·W = S) and the
// location/weight widths; throws InputError naming the mismatch.
MsDeformShape msdeform_shape(const RowMatrix& value, const std::vector<LevelShape>& levels, int heads,
                             int points, const RowMatrix& loc, const RowMatrix& weights);

// loc: [Lq, M·L·P·2]; weights: [Lq, M·L·P]. Returns [Lq, M·D].
RowMatrix msdeform_attn_reference(const RowMatrix& value, const std::vector<LevelShape>& levels, int heads,
                                  int points, const RowMatrix& loc, const RowMatrix& weights);

// The same sum taken on the module's input [S, C] before value_proj
// (proj_w [M·D, C], proj_b [M·D]): each head's sampled C channels times its
// rows of proj_w, plus proj_b times the corner weights that fell inside a map
// (zero padding pads the projected value, bias included). Equals
// msdeform_attn_reference(input·proj_wᵀ + proj_b, ...) up to rounding.
RowMatrix msdeform_sample_proj_reference(const RowMatrix& input, const std::vector<LevelShape>& levels,
                                         int heads, int points, const RowMatrix& loc,
                                         const RowMatrix& weights, const RowMatrix& proj_w,
                                         const Vector& proj_b);

// Whether the Vulkan kernel of msdeform_sample_proj holds `channels` input
// columns (a multiple of 4) and L·P `samples` per head in its shared memory.
bool msdeform_sample_proj_fits(int64_t channels, int64_t samples);

// Whether the module samples its input and projects after
// (msdeform_sample_proj) instead of projecting all `tokens` first: with
// `queries` rows, `heads` heads, `channels` input columns and L·P `samples`
// per head. Few queries on a large memory (the hand decoder; the detector
// decoder of a small model), by a measured cost rule, within what the
// Vulkan kernel supports.
bool msdeform_projects_after(int64_t queries, int heads, int64_t tokens, int64_t channels, int64_t samples);

struct MsDeformWeights {
  RowMatrix value_proj_w, sampling_offsets_w, attention_weights_w, output_proj_w;  // PyTorch [out, in]
  Vector value_proj_b, sampling_offsets_b, attention_weights_b, output_proj_b;
};

// Sampling locations [Lq, M·L·P·2] from raw offsets [Lq, M·L·P·2] and the
// references [Lq, L·ref_dim] (ref_dim 2: (x, y) per level; 4: (cx, cy, w, h)).
RowMatrix msdeform_locations_reference(const RowMatrix& offsets, const RowMatrix& reference, int ref_dim,
                                       const std::vector<LevelShape>& levels, int heads, int points);

// Softmax over each group of L·P consecutive logits: [Lq, M·L·P] → same.
RowMatrix msdeform_softmax_reference(const RowMatrix& logits, int group);

// The whole module: query [Lq, d], reference [Lq, L·ref_dim], input [S, d]
// (the flattened multi-level feature map) → [Lq, d].
RowMatrix msdeform_module_reference(const RowMatrix& query, const RowMatrix& reference, int ref_dim,
                                    const RowMatrix& input, const std::vector<LevelShape>& levels, int heads,
                                    int points, const MsDeformWeights& w);

// The module as graph nodes: three linears, the fused msdeform_sample op and
// output_proj (or, where msdeform_projects_after says so, two linears,
// msdeform_sample_proj on the input and output_proj). Weights are found by their checkpoint names under
// `prefix` (e.g. "transformer.encoder.layers.0.self_attn"): value_proj, sampling_offsets, attention_weights,
// output_proj (.weight [out, in], .bias). query [Lq, d], reference [Lq, L|1, 2|4], input [S, d], shapes [L,
// 2] int32. Returns [Lq, d].
TensorId add_msdeform_module(Graph& g, TensorId query, TensorId reference, TensorId input, TensorId shapes,
                             const std::string& prefix, int heads = 8, int points = 4);

}  // namespace scalehp
