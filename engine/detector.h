#pragma once
// The detector of SPEC §3 as graphs, in the order of the SPEC:
//
//   encoder graph:  image -> swin_stage × 4 -> input_projection -> encoder_layer × N
//                   -> the query-selection head (enc_output, contrastive logits)
//                      for every image token
//   (CPU)           top-num_queries over the tokens' best text logit
//   decoder graph:  the selected tokens' reference boxes (enc_output, box head,
//                   proposals) -> decoder_layer × N, each with its box head
//                   (the refined reference and the box) and contrastive logits
//   (CPU)           score filter + NMS (engine/detection_filter.h)
//
// Top-k and the filter run on the CPU between graph runs: they produce index
// lists that decide the shape of what follows (which tokens, how many hands),
// their inputs are a few kilobytes, and a sort over ≤ 30k scores costs well under
// a millisecond, far less than one more submit-and-wait on the device.
#include <array>
#include <vector>

#include "graph.h"
#include "model.h"

namespace scalehp {

// Sizes of the feature maps for one input size.
struct DetectorLevels {
  int input_h = 0, input_w = 0;                    // network input
  std::vector<std::array<int, 2>> stage_hw;        // Swin stages (H, W)
  std::vector<std::array<int, 2>> hw;              // the feature levels (H, W)
  int tokens() const;                              // S = Σ H·W
};

DetectorLevels detector_levels(const ModelConfig& c, int input_h, int input_w);

// How the encoder's image–text fusion blocks are computed: as SPEC §3 writes
// them, with the text folded into the image-side projections (the same
// outputs to rounding, without any [S, fusion_embed_dim] tensor), or
// whichever needs fewer multiply-adds (fusion_folds_text).
enum class FusionForm { Cheaper, Unfolded, Folded };
bool fusion_folds_text(const ModelConfig& c);

// Inputs: "input" [3, H, W]. Kept outputs: "memory" [S, d], "text" [T, d],
// "enc_logits" [S, T]. Intermediates carry the golden-file names (enc_src,
// enc_layer0_memory, enc_output_memory, ...).
Graph build_encoder_graph(const Model& m, const DetectorLevels& levels,
                          FusionForm form = FusionForm::Cheaper);

// The number of queries for this input (num_queries, or all tokens if fewer).
int decoder_queries(const ModelConfig& c, const DetectorLevels& levels);

// Inputs: "memory" [S, d], "text" [T, d], and of the Q selected tokens
// "selected_memory" [Q, d] (their memory rows, zero where the proposal is
// invalid) and "selected_proposals" [Q, 4]. Kept outputs:
// "enc_selected_coord_unsig" [Q, 4] (proposal + box head, logit space, +inf at
// invalid proposals), "dec_reference" [Q, 4] (its sigmoid), and per layer i
// dec_layer{i}_hidden [Q, d], dec_layer{i}_references [Q, 4] (the refined
// reference boxes), dec_layer{i}_boxes [Q, 4] (the boxes), dec_layer{i}_logits [Q, T].
Graph build_decoder_graph(const Model& m, const DetectorLevels& levels);

// The proposals of every token in logit space, [S, 4]: centre at the cell's
// centre, w = h = 0.05·2^level; +inf in all four where any coordinate falls
// outside (0.01, 0.99): such a proposal is invalid and its memory is zeroed.
HostTensor encoder_proposals(const DetectorLevels& levels);
bool proposal_valid(const HostTensor& proposals, int64_t token);

// The level shapes as the int32 [L, 2] tensor msdeform_sample reads.
HostTensor level_shapes_tensor(const DetectorLevels& levels);

}  // namespace scalehp
