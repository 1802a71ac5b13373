#pragma once
// The architecture of a ScaleHP model: the `scalehp.config` metadata of the
// model file (SPEC §8) as a checked struct. Field names are those of the JSON
// (tools/python/scalehp_ref/config.py writes them), and every error names the
// field: "scalehp.config: 'hand.num_heads' must be a positive integer".
#include <string>
#include <vector>

namespace scalehp {

// The most backbone stages a configuration may have (SwinConfig::depths).
constexpr int kMaxStages = 8;

struct SwinConfig {
  int embed_dim = 96;
  std::vector<int> depths = {2, 2, 6, 2};
  std::vector<int> num_heads = {3, 6, 12, 24};
  int window_size = 7;
  double mlp_ratio = 4.0;
  int patch_size = 4;
  std::vector<int> out_indices = {1, 2, 3};
  int stage_dim(int i) const { return embed_dim << i; }
  int mlp_hidden(int i) const { return int(stage_dim(i) * mlp_ratio); }
};

struct TextConfig {
  int num_tokens = 4;
  int max_text_len = 256;
  int text_heads = 4;
  int text_ffn = 1024;
  int fusion_embed_dim = 1024;
  int fusion_heads = 4;
};

enum class ScaleToken { none, independent, scale_sees_joints, joints_see_scale, bidirectional };
const char* scale_token_name(ScaleToken t);

struct HandConfig {
  int layers = 6;
  int num_heads = 8;
  int dim_feedforward = 2048;
  int n_points = 4;
  int num_joints = 21;
  ScaleToken scale_token = ScaleToken::bidirectional;
  double scale_prior_m = 0.03;
  // The scale token exists (one of the attention variants); `none` and
  // `independent` have only the joint streams.
  bool has_scale_token() const {
    return scale_token != ScaleToken::none && scale_token != ScaleToken::independent;
  }
};

struct ModelConfig {
  std::string name;
  SwinConfig backbone;
  int hidden_dim = 256;
  int num_heads = 8;
  int enc_layers = 6;
  int dec_layers = 6;
  int dim_feedforward = 2048;
  int num_feature_levels = 4;
  int enc_n_points = 4;
  int dec_n_points = 4;
  int num_queries = 900;
  TextConfig text;
  HandConfig hand;
  int long_edge = 1280;  // input.long_edge
  double box_threshold = 0.3;
  double nms_iou = 0.5;
  int max_hands = 10;

  // GroupNorm groups of the input projections: 32 when the hidden size allows
  // it (Grounding DINO), else 8 (the reference model's rule for small models).
  int group_norm_groups() const { return hidden_dim % 32 == 0 ? 32 : 8; }
};

// Parses and checks the JSON text; `label` names the source in errors.
// Throws InputError naming the field.
ModelConfig parse_model_config(const std::string& json_text, const std::string& label);

}  // namespace scalehp
