// The model's config (scalehp.config): every field checked, and the error
// names the field.
#include <gtest/gtest.h>

#include <functional>
#include <nlohmann/json.hpp>

#include "error.h"
#include "model_config.h"

namespace scalehp {
namespace {

nlohmann::json tiny() {
  return nlohmann::json::parse(R"({
    "name": "tiny", "backbone": {"kind": "swin", "embed_dim": 16, "depths": [1, 1, 2, 1],
    "num_heads": [1, 2, 2, 4], "window_size": 7, "mlp_ratio": 4.0, "patch_size": 4, "out_indices": [1, 2, 3]},
    "hidden_dim": 32, "num_heads": 2, "enc_layers": 1, "dec_layers": 2, "dim_feedforward": 48,
    "num_feature_levels": 4, "enc_n_points": 4, "dec_n_points": 4, "num_queries": 12,
    "text": {"num_tokens": 4, "max_text_len": 256, "text_heads": 2, "text_ffn": 40, "fusion_embed_dim": 32,
             "fusion_heads": 2, "fusion_init": 1e-4},
    "hand": {"layers": 3, "num_heads": 2, "dim_feedforward": 40, "n_points": 4, "num_joints": 21,
             "scale_token": "bidirectional", "scale_prior_m": 0.03},
    "input": {"long_edge": 96}, "box_threshold": 0.3, "nms_iou": 0.5, "max_hands": 10})");
}

std::string error_of(const std::function<void(nlohmann::json&)>& edit) {
  nlohmann::json j = tiny();
  edit(j);
  try {
    parse_model_config(j.dump(), "m.safetensors");
  } catch (const InputError& e) {
    return e.what();
  }
  return "";
}

TEST(ModelConfig, ReadsEveryField) {
  const ModelConfig c = parse_model_config(tiny().dump(), "m");
  EXPECT_EQ(c.hidden_dim, 32);
  EXPECT_EQ(c.backbone.depths, (std::vector<int>{1, 1, 2, 1}));
  EXPECT_EQ(c.backbone.stage_dim(3), 128);
  EXPECT_EQ(c.hand.scale_token, ScaleToken::bidirectional);
  EXPECT_TRUE(c.hand.has_scale_token());
  EXPECT_EQ(c.long_edge, 96);
  EXPECT_EQ(c.group_norm_groups(), 32);
  EXPECT_DOUBLE_EQ(c.hand.scale_prior_m, 0.03);
}

TEST(ModelConfig, ErrorsNameTheField) {
  struct Case {
    std::function<void(nlohmann::json&)> edit;
    std::string field;
  };
  const std::vector<Case> cases = {
      {[](auto& j) { j.erase("hidden_dim"); }, "'hidden_dim' is missing"},
      {[](auto& j) { j["hidden_dim"] = -32; }, "'hidden_dim' must be a positive integer"},
      {[](auto& j) { j["hidden_dim"] = 33; }, "num_heads"},
      {[](auto& j) { j["num_heads"] = "two"; }, "'num_heads'"},
      {[](auto& j) { j["backbone"]["kind"] = "resnet"; }, "'backbone.kind'"},
      {[](auto& j) { j["backbone"]["depths"] = {1, 1}; }, "'backbone.num_heads'"},
      {[](auto& j) { j["backbone"]["out_indices"] = {3, 1}; }, "'backbone.out_indices'"},
      // 33 stages shifted patch_size and embed_dim past an int (the coarsest cell read 512 at 40)
      {[](auto& j) { j["backbone"]["depths"] = j["backbone"]["num_heads"] = std::vector<int>(33, 1); },
       "'backbone.depths' must have at most 8 stages, got 33"},
      {[](auto& j) { j["num_feature_levels"] = 5; }, "'num_feature_levels'"},
      {[](auto& j) { j["box_threshold"] = 1.5; }, "'box_threshold'"},
      {[](auto& j) { j["nms_iou"] = nullptr; }, "'nms_iou'"},
      {[](auto& j) { j["hand"]["scale_token"] = "both"; }, "'hand.scale_token'"},
      {[](auto& j) { j["hand"]["num_joints"] = 20; }, "'hand.num_joints'"},
      {[](auto& j) { j["hand"]["scale_prior_m"] = 0; }, "'hand.scale_prior_m'"},
      {[](auto& j) { j["text"]["fusion_heads"] = 3; }, "'text.fusion_heads'"},
      {[](auto& j) { j["input"]["long_edge"] = 1e9; }, "'input.long_edge'"},
      {[](auto& j) { j["input"]["long_edge"] = 31; }, "'input.long_edge' must be at least patch_size * 2^(stages - 1) = 32"},
      {[](auto& j) { j["num_queries"] = 1 << 30; }, "'num_queries'"},
  };
  for (const Case& c : cases) {
    const std::string e = error_of(c.edit);
    EXPECT_NE(e.find(c.field), std::string::npos) << "expected '" << c.field << "' in: " << e;
    EXPECT_NE(e.find("m.safetensors"), std::string::npos) << e;
  }
  EXPECT_THROW(parse_model_config("{not json", "m"), InputError);
  EXPECT_THROW(parse_model_config("[1,2]", "m"), InputError);
}

TEST(ModelConfig, EveryScaleTokenVariantParses) {
  for (const char* v : {"none", "independent", "scale_sees_joints", "joints_see_scale", "bidirectional"}) {
    nlohmann::json j = tiny();
    j["hand"]["scale_token"] = v;
    const ModelConfig c = parse_model_config(j.dump(), "m");
    EXPECT_STREQ(scale_token_name(c.hand.scale_token), v);
  }
}

}  // namespace
}  // namespace scalehp
