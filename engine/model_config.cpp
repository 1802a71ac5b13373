#include "model_config.h"

#include <cmath>
#include <nlohmann/json.hpp>

#include "error.h"
#include "image.h"  // kMaxLongEdge
#include "json_parse.h"
#include "model_file.h"  // model_json_error
#include "number_text.h"

namespace scalehp {
namespace {

using nlohmann::json;

class Reader {
 public:
  explicit Reader(std::string label) : label_(std::move(label)) {}

  [[noreturn]] void fail(const std::string& field, const std::string& problem) const {
    throw InputError(label_ + ": scalehp.config: '" + field + "' " + problem);
  }
  const json& need(const json& obj, const std::string& key, const std::string& where) const {
    if (!obj.is_object() || !obj.contains(key)) fail(where + key, "is missing");
    return obj.at(key);
  }
  const json& object(const json& obj, const std::string& key, const std::string& where) const {
    const json& v = need(obj, key, where);
    if (!v.is_object()) fail(where + key, "must be an object");
    return v;
  }
  // Positive integers up to `max`: every size in the config bounds an
  // allocation or a loop, so an absurd one is refused here.
  int positive(const json& obj, const std::string& key, const std::string& where, int max = 1 << 16) const {
    const json& v = need(obj, key, where);
    if (!v.is_number_integer() || v.get<int64_t>() <= 0 || v.get<int64_t>() > max)
      fail(where + key, "must be a positive integer (at most " + std::to_string(max) + "), got " + v.dump());
    return int(v.get<int64_t>());
  }
  double number(const json& obj, const std::string& key, const std::string& where, double lo, double hi) const {
    const json& v = need(obj, key, where);
    if (!v.is_number() || !std::isfinite(v.get<double>()) || v.get<double>() < lo || v.get<double>() > hi)
      fail(where + key, "must be a number in [" + num(lo) + ", " + num(hi) + "], got " + v.dump());
    return v.get<double>();
  }
  std::vector<int> int_list(const json& obj, const std::string& key, const std::string& where, bool allow_zero,
                            int max) const {
    const json& v = need(obj, key, where);
    if (!v.is_array() || v.empty()) fail(where + key, "must be a non-empty list of integers");
    std::vector<int> out;
    for (const json& e : v) {
      if (!e.is_number_integer() || e.get<int64_t>() < (allow_zero ? 0 : 1) || e.get<int64_t>() > max)
        fail(where + key, "must hold integers in [" + std::string(allow_zero ? "0" : "1") + ", " +
                              std::to_string(max) + "], got " + e.dump());
      out.push_back(int(e.get<int64_t>()));
    }
    return out;
  }

 private:
  static std::string num(double v) { return format_general(v); }
  std::string label_;
};

}  // namespace

const char* scale_token_name(ScaleToken t) {
  switch (t) {
    case ScaleToken::none: return "none";
    case ScaleToken::independent: return "independent";
    case ScaleToken::scale_sees_joints: return "scale_sees_joints";
    case ScaleToken::joints_see_scale: return "joints_see_scale";
    case ScaleToken::bidirectional: return "bidirectional";
  }
  return "?";
}

ModelConfig parse_model_config(const std::string& json_text, const std::string& label) {
  if (json_text.compare(0, 3, "\xef\xbb\xbf") == 0)
    throw InputError(label + ": scalehp.config is not valid JSON (it begins with a UTF-8 byte-order mark)");
  json j;
  try {
    j = parse_json(json_text);
  } catch (const InputError& e) {
    throw InputError(label + ": scalehp.config: " + e.what());
  } catch (const json::exception& e) {
    throw InputError(label + ": scalehp.config is not valid JSON (" +
                     model_json_error(e, json_text.data(), json_text.size()) + ")");
  }
  if (!j.is_object()) throw InputError(label + ": scalehp.config is not a JSON object");
  const Reader r(label);
  ModelConfig c;
  if (j.contains("name") && j["name"].is_string()) c.name = j["name"].get<std::string>();

  const json& bb = r.object(j, "backbone", "");
  if (!bb.contains("kind") || bb["kind"] != "swin")
    r.fail("backbone.kind", "must be \"swin\", got " + (bb.contains("kind") ? bb["kind"].dump() : "nothing"));
  c.backbone.embed_dim = r.positive(bb, "embed_dim", "backbone.", 4096);
  c.backbone.depths = r.int_list(bb, "depths", "backbone.", false, 64);
  c.backbone.num_heads = r.int_list(bb, "num_heads", "backbone.", false, 256);
  c.backbone.window_size = r.positive(bb, "window_size", "backbone.", 64);
  c.backbone.mlp_ratio = r.number(bb, "mlp_ratio", "backbone.", 0.25, 16);
  c.backbone.patch_size = r.positive(bb, "patch_size", "backbone.", 64);
  c.backbone.out_indices = r.int_list(bb, "out_indices", "backbone.", true, 16);
  // Stage widths are embed_dim << stage and the coarsest cell patch_size << (stages - 1): a
  // bound on the stage count keeps both in an int (Swin has 4).
  if (c.backbone.depths.size() > size_t(kMaxStages))
    r.fail("backbone.depths", "must have at most " + std::to_string(kMaxStages) + " stages, got " +
                                  std::to_string(c.backbone.depths.size()));
  const int stages = int(c.backbone.depths.size());
  if (int(c.backbone.num_heads.size()) != stages)
    r.fail("backbone.num_heads", "must have one entry per stage (" + std::to_string(stages) + ")");
  for (int i = 0; i < stages; ++i)
    if (c.backbone.stage_dim(i) % c.backbone.num_heads[size_t(i)] != 0)
      r.fail("backbone.num_heads", "must divide each stage's width (stage " + std::to_string(i) + ": " +
                                       std::to_string(c.backbone.stage_dim(i)) + ")");
  for (size_t i = 0; i < c.backbone.out_indices.size(); ++i) {
    const int o = c.backbone.out_indices[i];
    if (o >= stages || (i > 0 && o <= c.backbone.out_indices[i - 1]))
      r.fail("backbone.out_indices", "must be increasing stage indices below " + std::to_string(stages));
  }

  c.hidden_dim = r.positive(j, "hidden_dim", "", 4096);
  c.num_heads = r.positive(j, "num_heads", "", 256);
  c.enc_layers = r.positive(j, "enc_layers", "", 64);
  c.dec_layers = r.positive(j, "dec_layers", "", 64);
  c.dim_feedforward = r.positive(j, "dim_feedforward", "", 65536);
  c.num_feature_levels = r.positive(j, "num_feature_levels", "", 6);
  c.enc_n_points = r.positive(j, "enc_n_points", "", 32);
  c.dec_n_points = r.positive(j, "dec_n_points", "", 32);
  c.num_queries = r.positive(j, "num_queries", "", 10000);
  c.max_hands = r.positive(j, "max_hands", "", 100);
  c.box_threshold = r.number(j, "box_threshold", "", 0, 1);
  c.nms_iou = r.number(j, "nms_iou", "", 0, 1);
  if (c.num_feature_levels != int(c.backbone.out_indices.size()) + 1)
    r.fail("num_feature_levels", "must be len(backbone.out_indices) + 1 = " +
                                     std::to_string(c.backbone.out_indices.size() + 1));
  if (c.hidden_dim % c.num_heads != 0) r.fail("num_heads", "must divide hidden_dim");
  if (c.hidden_dim % 2 != 0) r.fail("hidden_dim", "must be even (sine embeddings of hidden_dim/2 per axis)");
  if (c.hidden_dim % c.group_norm_groups() != 0) r.fail("hidden_dim", "must be a multiple of 8 (GroupNorm)");

  const json& tx = r.object(j, "text", "");
  c.text.num_tokens = r.positive(tx, "num_tokens", "text.", 256);
  c.text.max_text_len = r.positive(tx, "max_text_len", "text.", 4096);
  c.text.text_heads = r.positive(tx, "text_heads", "text.", 256);
  c.text.text_ffn = r.positive(tx, "text_ffn", "text.", 65536);
  c.text.fusion_embed_dim = r.positive(tx, "fusion_embed_dim", "text.", 65536);
  c.text.fusion_heads = r.positive(tx, "fusion_heads", "text.", 256);
  if (c.text.num_tokens > c.text.max_text_len) r.fail("text.num_tokens", "must not exceed text.max_text_len");
  if (c.hidden_dim % c.text.text_heads != 0) r.fail("text.text_heads", "must divide hidden_dim");
  if (c.text.fusion_embed_dim % c.text.fusion_heads != 0)
    r.fail("text.fusion_heads", "must divide text.fusion_embed_dim");

  const json& hd = r.object(j, "hand", "");
  c.hand.layers = r.positive(hd, "layers", "hand.", 64);
  c.hand.num_heads = r.positive(hd, "num_heads", "hand.", 256);
  c.hand.dim_feedforward = r.positive(hd, "dim_feedforward", "hand.", 65536);
  c.hand.n_points = r.positive(hd, "n_points", "hand.", 32);
  c.hand.num_joints = r.positive(hd, "num_joints", "hand.", 64);
  c.hand.scale_prior_m = r.number(hd, "scale_prior_m", "hand.", 1e-4, 10);
  if (c.hand.num_joints != 21) r.fail("hand.num_joints", "must be 21 (the FreiHAND joints)");
  if (c.hidden_dim % c.hand.num_heads != 0) r.fail("hand.num_heads", "must divide hidden_dim");
  const json& st = r.need(hd, "scale_token", "hand.");
  const std::string variant = st.is_string() ? st.get<std::string>() : "";
  bool known = false;
  for (ScaleToken t : {ScaleToken::none, ScaleToken::independent, ScaleToken::scale_sees_joints,
                       ScaleToken::joints_see_scale, ScaleToken::bidirectional})
    if (variant == scale_token_name(t)) c.hand.scale_token = t, known = true;
  if (!known)
    r.fail("hand.scale_token",
           "must be one of none|independent|scale_sees_joints|joints_see_scale|bidirectional, got " + st.dump());

  c.long_edge = r.positive(r.object(j, "input", ""), "long_edge", "input.", kMaxLongEdge);
  // Below one cell of the coarsest stage the image is all padding there: no model runs on it.
  const int coarsest = c.backbone.patch_size << (stages - 1);
  if (c.long_edge < coarsest)
    r.fail("input.long_edge", "must be at least patch_size * 2^(stages - 1) = " + std::to_string(coarsest) +
                                  " (one cell of the coarsest stage), got " + std::to_string(c.long_edge));
  return c;
}

}  // namespace scalehp
