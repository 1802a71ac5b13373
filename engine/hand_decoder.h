#pragma once
// ScaleHP's metric 2D–3D hand decoder (SPEC §5) as one graph batched over the
// K kept hands.
//
// Token layout, stream-major: [K scale tokens | K·21 2D-joint tokens | K·21
// 3D-joint tokens] (hand k's joint j of a stream at row k·21 + j of that
// stream's block), so that each stream's deformable cross-attention, FFN and
// reference refinement run on one contiguous row block with its own weights.
// The global self-attention sees all rows; its additive mask blocks pairs of
// tokens of different hands, and applies the scale-token variant's one-way
// masks. Without a scale token (variants none and independent) the first block
// is absent.
#include <vector>

#include "detector.h"
#include "graph.h"
#include "model.h"

namespace scalehp {

struct HandTokenLayout {
  int K = 0;
  bool scale_token = false;
  int joints = 21;
  int scale_row(int k) const { return k; }
  int joint2d_row(int k, int j) const { return (scale_token ? K : 0) + k * joints + j; }
  int joint3d_row(int k, int j) const { return (scale_token ? K : 0) + K * joints + k * joints + j; }
  int rows() const { return (scale_token ? K : 0) + 2 * K * joints; }
};

HandTokenLayout hand_token_layout(const ModelConfig& c, int K);

// Inputs: "memory" [S, d] (the detector's encoder output), "tokens" [rows, d],
// "ref_xy" [rows, 2], "ref_wh" [rows, 2] (from hand_decoder_inputs), and for
// the `independent` variant "instances" [K, d]. Kept outputs: per layer i
// hand_layer{i}_tokens and hand_layer{i}_ref_xy (stream-major), and the heads
// of the last layer: "hand_j2d" [K·21, 2] (normalized), "hand_j3d" [K·21, 3]
// (not yet root-subtracted), and "hand_scale" [K, 1] (absent for `none`).
Graph build_hand_decoder_graph(const Model& m, const DetectorLevels& levels, int K);

struct HandDecoderInputs {
  HostTensor tokens, ref_xy, ref_wh, instances;
};

// The initial tokens of SPEC §5 for K hands, from each hand's final decoder
// hidden state Q̃ [K, d] and reference box R̃ [K, 4] (cx, cy, w, h):
// q_s = Q̃, Q2D = Q̃ + E2D, Q3D = Q̃ + E3D, every token starting at R̃.
HandDecoderInputs hand_decoder_inputs(const Model& m, const HostTensor& instances,
                                      const HostTensor& references);

}  // namespace scalehp
