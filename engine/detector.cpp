// The detector graphs (SPEC §3), block by block as the SPEC lists them. The
// tensor names follow the public checkpoint; the outputs of each stage carry
// the names of the reference model's golden files.
#include "detector.h"

#include <algorithm>
#include <cmath>

#include "error.h"
#include "model_builder.h"
#include "number_text.h"
#include "pos_sine.h"

namespace scalehp {
namespace {

const std::string kBackbone = "backbone.0";

std::string idx(const std::string& prefix, int i) { return prefix + "." + std::to_string(i); }

// One Swin block: (shifted) window attention and the MLP, both pre-norm with
// residuals. Tokens x [h·w, C]; padding to whole windows and the cyclic shift
// live in the window partition/reverse ops.
TensorId swin_block(ModelBuilder& b, TensorId x, const std::string& p, int C, int heads, int h, int w, int window,
                    int shift, int mlp_hidden) {
  const Attrs win{{"H", std::to_string(h)}, {"W", std::to_string(w)}, {"window", std::to_string(window)},
                  {"shift", std::to_string(shift)}};
  const TensorId y = b.layernorm(x, p + ".norm1", C);
  const TensorId windows = b.op("swin_window_partition", {y}, win, p + ".windows");
  const TensorId qkv = b.linear(windows, p + ".attn.qkv", C, 3 * C);
  const int table = (2 * window - 1) * (2 * window - 1);
  Attrs att = win;
  att.set("heads", std::to_string(heads));
  const TensorId a = b.op("swin_window_attention", {qkv, b.w(p + ".attn.relative_position_bias_table", {table, heads})},
                          att, p + ".attn.core");
  const TensorId proj = b.linear(a, p + ".attn.proj", C, C);
  const TensorId back = b.op("swin_window_reverse", {proj}, win, p + ".attn.tokens");
  const TensorId x1 = b.add(x, back, p + ".residual1");
  const TensorId hdn = b.linear(b.layernorm(x1, p + ".norm2", C), p + ".mlp.fc1", C, mlp_hidden, "gelu");
  return b.linear(hdn, p + ".mlp.fc2", mlp_hidden, C, "none", x1);
}

// Patch merging: the four 2×2 phases concatenated, LayerNorm(4C), Linear(4C→2C).
TensorId patch_merging(ModelBuilder& b, TensorId x, const std::string& p, int C, int h, int w) {
  const TensorId merged =
      b.op("swin_patch_merge", {x}, {{"H", std::to_string(h)}, {"W", std::to_string(w)}}, p + ".merged");
  return b.linear(b.layernorm(merged, p + ".norm", 4 * C), p + ".reduction", 4 * C, 2 * C, "none", kNoTensor, false);
}

// Swin-T: patch embedding, the stages, and the normed outputs of out_indices
// as tokens [h·w, C_i].
std::vector<TensorId> swin_backbone(ModelBuilder& b, TensorId image, const ModelConfig& c, const DetectorLevels& lv) {
  const SwinConfig& s = c.backbone;
  const int C0 = s.embed_dim, p = s.patch_size;
  const std::string pe = kBackbone + ".patch_embed";
  const TensorId map = b.op("conv2d", {image, b.w(pe + ".proj.weight", {C0, 3, p, p}), b.w(pe + ".proj.bias", {C0})},
                            {{"stride", std::to_string(p)}, {"pad", "0"}, {"pad_to_stride", "1"}}, pe + ".proj.out");
  TensorId x = b.layernorm(b.op("transpose", {map}, {}, pe + ".tokens"), pe + ".norm", C0);
  std::vector<TensorId> outs;
  for (int i = 0; i < int(s.depths.size()); ++i) {
    const int C = s.stage_dim(i), h = lv.stage_hw[size_t(i)][0], w = lv.stage_hw[size_t(i)][1];
    const std::string stage = idx(kBackbone + ".layers", i);
    for (int j = 0; j < s.depths[size_t(i)]; ++j)
      x = swin_block(b, x, idx(stage + ".blocks", j), C, s.num_heads[size_t(i)], h, w, s.window_size,
                     j % 2 == 0 ? 0 : s.window_size / 2, s.mlp_hidden(i));
    for (size_t k = 0; k < s.out_indices.size(); ++k)
      if (s.out_indices[k] == i)
        outs.push_back(b.layernorm(x, kBackbone + ".norm" + std::to_string(i), C, kNoTensor,
                                   "backbone_out" + std::to_string(k)));
    if (i + 1 < int(s.depths.size())) x = patch_merging(b, x, stage + ".downsample", C, h, w);
  }
  return outs;
}

// GroupNorm needs the map layout: tokens [h·w, d] -> [d, h, w] -> norm -> tokens.
TensorId group_norm_tokens(ModelBuilder& b, TensorId tokens, const std::string& p, int d, int groups) {
  // groupnorm takes the token-major map as it is: the same statistics, no transposes.
  return b.op("groupnorm", {tokens, b.w(p + ".weight", {d}), b.w(p + ".bias", {d})},
              {{"groups", std::to_string(groups)}}, p + ".out");
}

// Input projection: per level 1×1 conv (a linear on tokens) + GroupNorm, and
// a 4th level from a 3×3 stride-2 conv on the last backbone map. Returns the
// flattened multi-level tokens [S, d], level-major.
TensorId input_projection(ModelBuilder& b, const std::vector<TensorId>& feats, const ModelConfig& c,
                          const DetectorLevels& lv) {
  const int d = c.hidden_dim, G = c.group_norm_groups();
  std::vector<TensorId> levels;
  int last_C = 0;
  for (size_t k = 0; k < feats.size(); ++k) {
    const int C = c.backbone.stage_dim(c.backbone.out_indices[k]);
    const std::string p = idx("input_proj", int(k));
    HostTensor conv = b.m.weight(p + ".0.weight", {d, C, 1, 1});
    conv.shape = {d, C};  // a 1×1 conv is a linear on tokens
    const TensorId y = b.op("linear", {feats[k], b.constant(p + ".0.weight", conv), b.w(p + ".0.bias", {d}), kNoTensor},
                            {{"act", "none"}}, p + ".0.out");
    levels.push_back(group_norm_tokens(b, y, p + ".1", d, G));
    last_C = C;
  }
  const int k = int(feats.size());
  const std::string p = idx("input_proj", k);
  const auto& src_hw = lv.hw[size_t(k - 1)];
  const TensorId weight = b.w(p + ".0.weight", {d, last_C, 3, 3}), bias = b.w(p + ".0.bias", {d});
  TensorId tokens;
  if (last_C % 4 == 0) {  // the token-major conv reads 4 channels per fetch
    tokens = b.op(
        "conv2d", {feats.back(), weight, bias},
        {{"stride", "2"}, {"pad", "1"}, {"H", std::to_string(src_hw[0])}, {"W", std::to_string(src_hw[1])}},
        p + ".0.out");
  } else {
    const TensorId map = b.op("transpose", {feats.back()},
                              {{"shape", std::to_string(last_C) + "," + std::to_string(src_hw[0]) + "," +
                                             std::to_string(src_hw[1])}},
                              p + ".input");
    tokens = b.op("transpose",
                  {b.op("conv2d", {map, weight, bias}, {{"stride", "2"}, {"pad", "1"}}, p + ".0.map")}, {},
                  p + ".0.out");
  }
  levels.push_back(group_norm_tokens(b, tokens, p + ".1", d, G));
  return b.concat(levels, 0, "enc_src");
}

// Per image token: the 2-d sine position (T = 20) plus the level embedding.
HostTensor encoder_positions(const Model& m, const DetectorLevels& lv) {
  const int d = m.config().hidden_dim, L = int(lv.hw.size());
  const HostTensor level_embed = m.weight("transformer.level_embed", {L, d});
  HostTensor pos({lv.tokens(), d});
  int64_t row = 0;
  for (int l = 0; l < L; ++l) {
    const RowMatrix p = pos_sine2d_reference(lv.hw[size_t(l)][0], lv.hw[size_t(l)][1], d / 2, 20.f);
    for (int64_t r = 0; r < p.rows(); ++r, ++row)
      for (int j = 0; j < d; ++j) pos.f32()[row * d + j] = p(r, j) + level_embed.f32()[l * d + j];
  }
  return pos;
}

// Reference points of the encoder: each token's pixel centre, normalized [S, 1, 2].
HostTensor encoder_reference(const DetectorLevels& lv) {
  HostTensor ref({lv.tokens(), 1, 2});
  float* r = ref.f32();
  for (const auto& [h, w] : lv.hw)
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x) {
        *r++ = (float(x) + 0.5f) / float(w);
        *r++ = (float(y) + 0.5f) / float(h);
      }
  return ref;
}

}  // namespace

HostTensor encoder_proposals(const DetectorLevels& lv) {
  HostTensor proposals({lv.tokens(), 4});
  int64_t row = 0;
  for (size_t l = 0; l < lv.hw.size(); ++l) {
    const int h = lv.hw[l][0], w = lv.hw[l][1];
    const float wh = 0.05f * std::pow(2.f, float(l));
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x, ++row) {
        const float p[4] = {(float(x) + 0.5f) / float(w), (float(y) + 0.5f) / float(h), wh, wh};
        bool ok = true;
        for (float v : p) ok = ok && v > 0.01f && v < 0.99f;
        for (int j = 0; j < 4; ++j)
          proposals.f32()[row * 4 + j] = ok ? std::log(p[j] / (1.f - p[j])) : INFINITY;
      }
  }
  return proposals;
}

bool proposal_valid(const HostTensor& proposals, int64_t token) {
  return std::isfinite(proposals.f32()[token * 4]);
}

namespace {

// Sine embedding of the text position ids (T = 10000, d features).
HostTensor text_positions(const std::vector<int64_t>& ids, int d) {
  HostTensor pos({int64_t(ids.size()), d});
  const float two_pi = 6.283185307179586f;
  for (size_t t = 0; t < ids.size(); ++t)
    for (int k = 0; k < d; ++k) {
      const float dim_t = std::pow(10000.f, 2.f * float(k / 2) / float(d));
      const float a = float(ids[t]) * two_pi / dim_t;
      pos.f32()[t * d + k] = k % 2 == 0 ? std::sin(a) : std::cos(a);
    }
  return pos;
}

// The text self-attention mask as an additive mask: 0 inside a phrase block. A row that
// allows no token is refused: softmax over only blocked scores is NaN in the reference,
// and here it would be attention spread evenly over tokens the mask forbids.
HostTensor text_mask(const std::vector<int64_t>& allowed, int T, const std::string& label) {
  for (int i = 0; i < T; ++i)
    if (std::none_of(allowed.begin() + int64_t(i) * T, allowed.begin() + int64_t(i + 1) * T,
                     [](int64_t a) { return a != 0; }))
      throw InputError(label + ": tensor text.self_attention_mask: row " + std::to_string(i) +
                       " allows no token (text token " + std::to_string(i) + " would attend to nothing)");
  HostTensor m({T, T});
  for (int i = 0; i < T * T; ++i) m.f32()[i] = allowed[size_t(i)] ? 0.f : kBlocked;
  return m;
}

struct Streams {
  TensorId image, text;
};

// (1) Image–text bi-attention fusion: both directions share the image-query ×
// text-key scores (the reference clamps them at ±50000, which finite weights
// never reach). As written (SPEC §3), with E = fusion_embed_dim, H heads of
// D = E/H and σ = 1/√D:
//   q = v_proj(v) [S,E], k = l_proj(l) [T,E], vv = values_v_proj(v) [S,E], vl = values_l_proj(l) [T,E]
//   image: out_v_proj(softmax_t(σ q_h k_hᵀ) vl_h), text: out_l_proj(softmax_s(σ k_h q_hᵀ) vv_h)
// That costs three [S,d]×[d,E] products per layer for T = 4 text tokens.
Streams fusion_block_unfolded(ModelBuilder& b, Streams s, const std::string& p, const ModelConfig& c) {
  const int d = c.hidden_dim, E = c.text.fusion_embed_dim;
  const std::string heads = std::to_string(c.text.fusion_heads);
  const TensorId v = b.layernorm(s.image, p + ".layer_norm_v", d);
  const TensorId l = b.layernorm(s.text, p + ".layer_norm_l", d);
  const TensorId qv = b.linear(v, p + ".attn.v_proj", d, E);
  const TensorId kl = b.linear(l, p + ".attn.l_proj", d, E);
  const TensorId vv = b.linear(v, p + ".attn.values_v_proj", d, E);
  const TensorId vl = b.linear(l, p + ".attn.values_l_proj", d, E);
  const TensorId to_image = b.op("attention", {qv, kl, vl, kNoTensor}, {{"heads", heads}}, p + ".attn.image");
  const TensorId to_text = b.op("attention", {kl, qv, vv, kNoTensor}, {{"heads", heads}}, p + ".attn.text");
  const TensorId dv = b.linear(to_image, p + ".attn.out_v_proj", E, d);
  const TensorId dl = b.linear(to_text, p + ".attn.out_l_proj", E, d);
  const TensorId gv = b.op("mul", {dv, b.w(p + ".gamma_v", {d})}, {}, p + ".scaled_v");
  const TensorId gl = b.op("mul", {dl, b.w(p + ".gamma_l", {d})}, {}, p + ".scaled_l");
  // The residual is on the normalised streams, as in Grounding DINO's own block.
  return {b.add(v, gv, p + ".image"), b.add(l, gl, p + ".text")};
}

// The same block with the text folded into the image-side weights first
// (head_fold), so that no [S, E] tensor is made. Per head h, with the text's
// k_h, vl_h [T, D] and the weight blocks of the head:
//   scores z[s, (h,t)] = v_s · (σ k_h[t] W_q,h) + σ k_h[t] · b_q,h   one [S,d]×[d,H·T] linear
//   image:  Σ_t softmax_t(z) (vl_h[t] W_o,hᵀ) + b_o                   one [S,H·T]×[H·T,d] linear
//   text:   softmax_s(z)ᵀ v, then W_vv,h and b_vv,h per head (the softmax sums to 1, and the
//           bias of z is constant along s), then out_l_proj as written.
// gamma_v scales the image values and their bias, so that the residual add is
// the linear's. The image and text outputs are the same as before to rounding
// (the sums are associated differently).
Streams fusion_block_folded(ModelBuilder& b, Streams s, const std::string& p, const ModelConfig& c) {
  const int d = c.hidden_dim, E = c.text.fusion_embed_dim, H = c.text.fusion_heads, T = c.text.num_tokens;
  const int D = E / H, HT = H * T;
  const std::string heads = std::to_string(H), ht = std::to_string(HT);
  const double sigma = 1.0 / std::sqrt(double(D));
  auto fold = [&](TensorId x, TensorId w, double scale, bool transposed, const std::string& name,
                  TensorId factor = kNoTensor) {
    return b.op("head_fold", {x, w, factor},
                {{"heads", heads}, {"scale", format_shortest(scale)}, {"transposed", transposed ? "1" : "0"}},
                name);
  };
  const TensorId v = b.layernorm(s.image, p + ".layer_norm_v", d);
  const TensorId l = b.layernorm(s.text, p + ".layer_norm_l", d);
  const TensorId kl = b.linear(l, p + ".attn.l_proj", d, E);
  const TensorId vl = b.linear(l, p + ".attn.values_l_proj", d, E);
  const std::string q = p + ".attn.v_proj", o = p + ".attn.out_v_proj", vv = p + ".attn.values_v_proj";
  const TensorId keys =
      fold(kl, b.w(q + ".weight", {E, d}), sigma, false, p + ".attn.text_keys");  // [H·T, d]
  const TensorId key_bias = fold(kl, b.w(q + ".bias", {E}), sigma, true, p + ".attn.text_key_bias");  // [H·T]
  const TensorId scores = b.op("linear", {v, keys, key_bias, kNoTensor}, {}, p + ".attn.scores");  // [S, H·T]
  const int64_t S = b.g.tensor(v).shape[0];
  const TensorId by_head =
      b.op("reshape", {scores}, {{"shape", std::to_string(S * H) + "," + std::to_string(T)}},
           p + ".attn.scores_by_head");
  const TensorId probs =
      b.op("reshape", {b.op("softmax", {by_head, kNoTensor}, {}, p + ".attn.image_probs_by_head")},
           {{"shape", std::to_string(S) + "," + ht}}, p + ".attn.image_probs");
  // gamma_v folded in too: image + gamma_v ⊙ out_v_proj(·) is one linear with the residual.
  const TensorId gamma_v = b.w(p + ".gamma_v", {d});
  const TensorId values =
      fold(vl, b.w(o + ".weight", {d, E}), 1.0, true, p + ".attn.text_values", gamma_v);  // [d, H·T]
  const TensorId value_bias =
      b.op("mul", {b.w(o + ".bias", {d}), gamma_v}, {}, p + ".attn.scaled_value_bias");
  const TensorId image = b.op("linear", {probs, values, value_bias, v}, {}, p + ".image");
  // The attention op scales by 1/√d (one head of d): the queries carry √d·σ.
  const TensorId queries =
      fold(kl, b.w(q + ".weight", {E, d}), std::sqrt(double(d)) * sigma, false, p + ".attn.text_queries");
  const TensorId pooled =
      b.op("attention", {queries, v, v, kNoTensor}, {{"heads", "1"}}, p + ".attn.text_pooled");
  const TensorId per_head =
      b.op("linear_groups", {pooled, b.w(vv + ".weight", {E, d}), b.w(vv + ".bias", {E}), kNoTensor},
           {{"rows", row_counts(std::vector<int64_t>(size_t(H), T))}},
           p + ".attn.text_heads");  // [H·T, D], (h, t)
  // [H, T, D] -> [T, H, D]: the heads side by side again, as [T, E].
  const TensorId heads_rows = b.op("reshape", {per_head}, {{"shape", heads + "," + std::to_string(T * D)}},
                                   p + ".attn.text_heads_by_head");
  const TensorId to_text =
      b.op("transpose", {heads_rows},
           {{"inner", std::to_string(D)}, {"shape", std::to_string(T) + "," + std::to_string(E)}},
           p + ".attn.text");
  const TensorId dl = b.linear(to_text, p + ".attn.out_l_proj", E, d);
  const TensorId gl = b.op("mul", {dl, b.w(p + ".gamma_l", {d})}, {}, p + ".scaled_l");
  return {image, b.add(l, gl, p + ".text")};
}

Streams fusion_block(ModelBuilder& b, Streams s, const std::string& p, const ModelConfig& c,
                     FusionForm form) {
  const bool folded = form == FusionForm::Folded || (form == FusionForm::Cheaper && fusion_folds_text(c));
  return folded ? fusion_block_folded(b, s, p, c) : fusion_block_unfolded(b, s, p, c);
}

// (2) Text self-attention layer, post-norm.
TensorId text_layer(ModelBuilder& b, TensorId text, TensorId pos, TensorId mask, const std::string& p,
                    const ModelConfig& c, const std::string& out) {
  const int d = c.hidden_dim;
  const TensorId q = b.add(text, pos, p + ".query");
  const TensorId sa = b.mha(q, q, text, p + ".self_attn", d, c.text.text_heads, mask);
  const TensorId x = b.layernorm(sa, p + ".norm1", d, text);
  return b.ffn(x, p + ".linear1", p + ".linear2", p + ".norm2", d, c.text.text_ffn, out);
}

// (3) Deformable self-attention on the image tokens, then the FFN.
TensorId encoder_layer(ModelBuilder& b, TensorId src, TensorId pos, TensorId ref, TensorId shapes,
                       const std::string& p, const ModelConfig& c, const std::string& out) {
  const int d = c.hidden_dim;
  const TensorId q = b.add(src, pos, p + ".query");
  const TensorId a = b.msdeform(q, ref, src, shapes, p + ".self_attn", d, c.num_feature_levels, c.num_heads,
                                c.enc_n_points);
  const TensorId x = b.layernorm(a, p + ".norm1", d, src);
  return b.ffn(x, p + ".linear1", p + ".linear2", p + ".norm2", d, c.dim_feedforward, out);
}

// The per-token head of query selection: enc_output + LayerNorm on the memory
// (invalid proposals zeroed) and the contrastive logits against the text. The
// box head runs in the decoder graph, on the selected tokens only.
void query_selection_logits(ModelBuilder& b, TensorId memory, TensorId text, const DetectorLevels& lv,
                            const ModelConfig& c) {
  const int d = c.hidden_dim;
  const HostTensor proposals = encoder_proposals(lv);
  HostTensor valid({lv.tokens(), d});
  for (int64_t s = 0; s < lv.tokens(); ++s)
    std::fill_n(valid.f32() + s * d, d, proposal_valid(proposals, s) ? 1.f : 0.f);
  const TensorId masked = b.op("mul", {memory, b.constant("enc_valid", std::move(valid))}, {}, "enc_masked_memory");
  const TensorId om = b.layernorm(b.linear(masked, "transformer.enc_output", d, d), "transformer.enc_output_norm", d,
                                  kNoTensor, "enc_output_memory");
  b.g.keep(b.op("linear", {om, text, kNoTensor, kNoTensor}, {{"act", "none"}}, "enc_logits"));
}

// The reference boxes of the selected tokens: the same enc_output + LayerNorm
// on their (masked) memory rows, enc_out_bbox_embed, plus their proposals, in
// logit space ("enc_selected_coord_unsig", +inf at an invalid proposal); the
// sigmoid of that ("dec_reference"). Row for row what the reference computes
// for every token before it gathers the selected ones.
TensorId selected_references(ModelBuilder& b, TensorId selected, TensorId proposals, const ModelConfig& c) {
  const int d = c.hidden_dim;
  const TensorId om = b.layernorm(b.linear(selected, "transformer.enc_output", d, d),
                                  "transformer.enc_output_norm", d, kNoTensor, "enc_selected_output_memory");
  const TensorId delta = b.mlp(om, "transformer.enc_out_bbox_embed", d, d, 4, 3);
  const TensorId coord = b.add(delta, proposals, "enc_selected_coord_unsig");
  const TensorId ref = b.op("sigmoid", {coord}, {}, "dec_reference");
  b.g.keep(coord);
  b.g.keep(ref);
  return ref;
}

// The decoder layer: self-attention, text cross-attention, deformable
// cross-attention with the 4-d box references, FFN; all post-norm.
TensorId decoder_layer(ModelBuilder& b, TensorId tgt, TensorId qpos, TensorId ref, TensorId memory, TensorId text,
                       TensorId shapes, const std::string& p, const ModelConfig& c, int Q) {
  const int d = c.hidden_dim;
  const TensorId q = b.add(tgt, qpos, p + ".query");
  tgt = b.layernorm(b.mha(q, q, tgt, p + ".self_attn", d, c.num_heads), p + ".norm2", d, tgt);
  const TensorId qt = b.add(tgt, qpos, p + ".text_query");
  tgt = b.layernorm(b.mha(qt, text, text, p + ".ca_text", d, c.num_heads), p + ".catext_norm", d, tgt);
  const TensorId qd = b.add(tgt, qpos, p + ".deform_query");
  const TensorId ref3 = b.op("reshape", {ref}, {{"shape", std::to_string(Q) + ",1,4"}}, p + ".reference");
  const TensorId ca = b.msdeform(qd, ref3, memory, shapes, p + ".cross_attn", d, c.num_feature_levels, c.num_heads,
                                 c.dec_n_points);
  tgt = b.layernorm(ca, p + ".norm1", d, tgt);
  return b.ffn(tgt, p + ".linear1", p + ".linear2", p + ".norm3", d, c.dim_feedforward);
}

}  // namespace

int DetectorLevels::tokens() const {
  int n = 0;
  for (const auto& [h, w] : hw) n += h * w;
  return n;
}

DetectorLevels detector_levels(const ModelConfig& c, int input_h, int input_w) {
  if (input_h <= 0 || input_w <= 0) throw InputError("detector: the input image is empty");
  DetectorLevels lv;
  lv.input_h = input_h;
  lv.input_w = input_w;
  const int p = c.backbone.patch_size;
  int h = (input_h + p - 1) / p, w = (input_w + p - 1) / p;
  for (size_t i = 0; i < c.backbone.depths.size(); ++i) {
    lv.stage_hw.push_back({h, w});
    h = (h + 1) / 2, w = (w + 1) / 2;
  }
  for (int o : c.backbone.out_indices) lv.hw.push_back(lv.stage_hw[size_t(o)]);
  const auto last = lv.hw.back();
  lv.hw.push_back({(last[0] - 1) / 2 + 1, (last[1] - 1) / 2 + 1});  // 3×3, stride 2, pad 1
  return lv;
}

HostTensor level_shapes_tensor(const DetectorLevels& lv) {
  HostTensor t({int64_t(lv.hw.size()), 2}, DType::I32);
  for (size_t l = 0; l < lv.hw.size(); ++l) {
    t.i32()[2 * l] = lv.hw[l][0];
    t.i32()[2 * l + 1] = lv.hw[l][1];
  }
  return t;
}

int decoder_queries(const ModelConfig& c, const DetectorLevels& lv) { return std::min(c.num_queries, lv.tokens()); }

bool fusion_folds_text(const ModelConfig& c) {
  // Multiply-adds per image token: as written 3·d·E (three projections) plus
  // 4·E·T (scores and values, both directions); folded 4·d·H·T (the scores,
  // the image values, and the text direction's attention over d columns).
  const int64_t d = c.hidden_dim, E = c.text.fusion_embed_dim, H = c.text.fusion_heads, T = c.text.num_tokens;
  return 4 * d * H * T < 3 * d * E + 4 * E * T;
}

Graph build_encoder_graph(const Model& m, const DetectorLevels& lv, FusionForm form) {
  const ModelConfig& c = m.config();
  const int d = c.hidden_dim, T = c.text.num_tokens;
  Graph g;
  ModelBuilder b(g, m);
  const TensorId image = g.input("input", {3, lv.input_h, lv.input_w});
  const std::vector<TensorId> feats = swin_backbone(b, image, c, lv);
  TensorId src = input_projection(b, feats, c, lv);
  const TensorId pos = b.constant("enc_pos", encoder_positions(m, lv));
  const TensorId ref = b.constant("enc_reference", encoder_reference(lv));
  const TensorId shapes = b.constant("level_shapes", level_shapes_tensor(lv));
  TensorId text = b.w("text.tokens", {T, d});
  const TensorId text_pos = b.constant("text_pos", text_positions(m.ints("text.position_ids", {T}), d));
  const TensorId mask =
      b.constant("text_mask", text_mask(m.bools("text.self_attention_mask", {T, T}), T, m.label()));
  for (int i = 0; i < c.enc_layers; ++i) {
    const std::string n = std::to_string(i);
    const Streams fused = fusion_block(b, {src, text}, "transformer.encoder.fusion_layers." + n, c, form);
    text = text_layer(b, fused.text, text_pos, mask, "transformer.encoder.text_layers." + n, c,
                      "enc_layer" + n + "_text");
    src = encoder_layer(b, fused.image, pos, ref, shapes, "transformer.encoder.layers." + n, c,
                        "enc_layer" + n + "_memory");
  }
  g.keep(src);
  g.keep(text);
  query_selection_logits(b, src, text, lv, c);
  return g;
}

Graph build_decoder_graph(const Model& m, const DetectorLevels& lv) {
  const ModelConfig& c = m.config();
  const int d = c.hidden_dim, T = c.text.num_tokens, Q = decoder_queries(c, lv);
  Graph g;
  ModelBuilder b(g, m);
  const TensorId memory = g.input("memory", {lv.tokens(), d});
  const TensorId text = g.input("text", {T, d});
  TensorId ref =
      selected_references(b, g.input("selected_memory", {Q, d}), g.input("selected_proposals", {Q, 4}), c);
  const TensorId shapes = b.constant("level_shapes", level_shapes_tensor(lv));
  TensorId tgt = b.constant("tgt", host_rows(m.weight("transformer.tgt_embed.weight", {c.num_queries, d}), 0, Q));
  const std::string feats = std::to_string(d / 2);
  for (int i = 0; i < c.dec_layers; ++i) {
    const std::string n = std::to_string(i);
    const TensorId sine = b.op("pos_sine_boxes", {ref}, {{"feats", feats}, {"temperature", "10000"}},
                               "dec_layer" + n + "_sine");
    const TensorId qpos = b.mlp(sine, "transformer.decoder.ref_point_head", 2 * d, d, d, 2);
    tgt = decoder_layer(b, tgt, qpos, ref, memory, text, shapes, "transformer.decoder.layers." + n, c, Q);
    const TensorId hidden = b.layernorm(tgt, "transformer.decoder.norm", d, kNoTensor, "dec_layer" + n + "_hidden");
    // The box head of this layer (shared weights in the public checkpoint,
    // stored once per layer name), from the layer's input reference, twice as
    // in Grounding DINO: on the raw output it refines the reference the next
    // layer and a kept hand start from; on the normalized output it gives the
    // box that is scored, suppressed and reported.
    const std::string bbox = "bbox_embed." + n;
    const TensorId inv = b.op("inverse_sigmoid", {ref}, {}, "dec_layer" + n + "_ref_logit");
    const TensorId refined = b.add(b.mlp(tgt, bbox, d, d, 4, 3), inv, "dec_layer" + n + "_reference_logit");
    const TensorId box = b.add(b.mlp(hidden, bbox, d, d, 4, 3), inv, "dec_layer" + n + "_box_logit");
    ref = b.op("sigmoid", {refined}, {}, "dec_layer" + n + "_references");
    const TensorId boxes = b.op("sigmoid", {box}, {}, "dec_layer" + n + "_boxes");
    const TensorId logits = b.op("linear", {hidden, text, kNoTensor, kNoTensor}, {{"act", "none"}},
                                 "dec_layer" + n + "_logits");
    g.keep(ref);
    g.keep(boxes);
    g.keep(hidden);
    g.keep(logits);
  }
  return g;
}

}  // namespace scalehp
