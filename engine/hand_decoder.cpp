// The hand decoder graph (SPEC §5), layer by layer as the SPEC states it.
#include "hand_decoder.h"

#include <cstring>

#include "error.h"
#include "model_builder.h"

namespace scalehp {
namespace {

const std::string kHand = "hand_decoder";

struct Stream {
  std::string tag;  // "s", "2d", "3d": the weight-name suffix
  int first, rows;  // row block in the token layout
};

std::vector<Stream> streams(const HandTokenLayout& t) {
  std::vector<Stream> s;
  if (t.scale_token) s.push_back({"s", 0, t.K});
  s.push_back({"2d", t.joint2d_row(0, 0), t.K * t.joints});
  s.push_back({"3d", t.joint3d_row(0, 0), t.K * t.joints});
  return s;
}

// Self-attention runs hand by hand: the rows are gathered from the
// stream-major layout into hand-major order (per hand: its scale token, its 21
// 2D tokens, its 21 3D tokens), attended as K independent sequences of
// tokens_per_hand() rows, and scattered back. Tokens of different hands never
// see each other, so this equals one attention over all rows with a
// block-diagonal mask, at 1/K of its work and without a K²-sized mask.
int tokens_per_hand(const HandTokenLayout& t) { return (t.scale_token ? 1 : 0) + 2 * t.joints; }

// Row of the stream-major layout for every hand-major position, and back.
HostTensor hand_major_rows(const HandTokenLayout& t, bool inverse) {
  HostTensor idx({t.rows()}, DType::I32);
  int n = 0;
  for (int k = 0; k < t.K; ++k) {
    std::vector<int> rows;
    if (t.scale_token) rows.push_back(t.scale_row(k));
    for (int j = 0; j < t.joints; ++j) rows.push_back(t.joint2d_row(k, j));
    for (int j = 0; j < t.joints; ++j) rows.push_back(t.joint3d_row(k, j));
    for (int r : rows) {
      if (inverse) idx.i32()[r] = n;
      else idx.i32()[n] = r;
      ++n;
    }
  }
  return idx;
}

// The mask inside one hand (hand-major order): the one-way variants block
// the scale token's row or column; the others attend everywhere.
HostTensor self_attention_mask(const HandTokenLayout& t, ScaleToken variant) {
  const int T = tokens_per_hand(t);
  HostTensor m({T, T});
  for (int q = 0; q < T; ++q)
    for (int k = 0; k < T; ++k) {
      const bool q_scale = t.scale_token && q == 0, k_scale = t.scale_token && k == 0;
      bool blocked = false;
      // scale_sees_joints: joints do not attend to the scale token.
      if (variant == ScaleToken::scale_sees_joints && !q_scale && k_scale) blocked = true;
      // joints_see_scale: the scale token attends only to itself.
      if (variant == ScaleToken::joints_see_scale && q_scale && q != k) blocked = true;
      m.f32()[int64_t(q) * T + k] = blocked ? kBlocked : 0.f;
    }
  return m;
}

struct HandMajor {
  TensorId gather, scatter, mask;
};

// One hand-decoder layer: positional embedding of every token's 4-d reference,
// global self-attention, then per stream deformable cross-attention, FFN and
// the refinement of the reference centre.
//
// The reference travels between layers as [rows, 4] boxes (xy, wh): the
// refinement xy <- sigmoid(inverse_sigmoid(xy) + FFN_R(Q)) is one box_refine
// of the first two coordinates, which keeps w and h. Each layer also keeps
// its xy as hand_layer{i}_ref_xy, the tensor the goldens name.
void hand_decoder_layer(ModelBuilder& b, TensorId& x, TensorId& ref4, TensorId& ref_xy, TensorId memory,
                        TensorId shapes, const HandMajor& hm, const std::string& p, const HandTokenLayout& t,
                        const ModelConfig& c, const std::string& out) {
  const int d = c.hidden_dim, heads = c.hand.num_heads;
  const TensorId sine =
      b.op("pos_sine_boxes", {ref4}, {{"feats", std::to_string(d / 2)}, {"temperature", "10000"}}, p + ".sine");
  const TensorId pos = b.mlp(sine, kHand + ".ref_point_head", 2 * d, d, d, 2);
  const TensorId q = b.add(x, pos, p + ".query");
  const TensorId qh = b.op("gather_rows", {q, hm.gather}, {}, p + ".query_by_hand");
  const TensorId xh = b.op("gather_rows", {x, hm.gather}, {}, p + ".tokens_by_hand");
  const TensorId sa = b.mha(qh, qh, xh, p + ".self_attn", d, heads, hm.mask, t.K);
  x = b.layernorm(b.op("gather_rows", {sa, hm.scatter}, {}, p + ".self_attn_by_stream"), p + ".norm_sa", d, x);
  // The streams' cross-attention queries, x + pos, in one add for all rows.
  const TensorId cq = b.add(x, pos, p + ".cross_query");
  // Each stream has its own weights; their linears run as one linear_groups
  // and their layernorms as one layernorm over the streams' row blocks
  // (scale token, 2D, 3D), the sampling per stream on row views, joined
  // again by an in-place concat.
  const std::vector<Stream> ss = streams(t);
  std::vector<int64_t> rows;
  for (const Stream& s : ss) rows.push_back(s.rows);
  // "ffn_%.linear1" -> every stream's checkpoint prefix, in row order.
  auto prefixes = [&](const std::string& part) {
    std::vector<std::string> out;
    for (const Stream& s : ss) out.push_back(p + "." + std::string(part).replace(part.find('%'), 1, s.tag));
    return out;
  };
  auto grouped = [&](TensorId in, const std::string& name, const std::string& part, int64_t width, int in_dim,
                     const std::string& act = "none", TensorId residual = kNoTensor) {
    std::vector<ModelBuilder::LinearPart> parts;
    for (const std::string& prefix : prefixes(part)) parts.push_back({prefix, width});
    return b.stacked_linear(in, p + "." + name, parts, in_dim, rows, act, residual);
  };
  auto stream_rows = [&](TensorId t_all, const Stream& s, const std::string& what) {
    return b.rows(t_all, s.first, s.rows, p + "." + s.tag + "." + what);
  };
  const int samples = heads * c.num_feature_levels * c.hand.n_points;
  // Offsets, then logits, per row: a stream's group of weights is its
  // sampling_offsets' rows, then its attention_weights'.
  std::vector<ModelBuilder::LinearPart> ol_parts;
  for (const Stream& s : ss) {
    const std::string ca = p + ".cross_attn_" + s.tag;
    ol_parts.push_back({ca + ".sampling_offsets", 2 * samples});
    ol_parts.push_back({ca + ".attention_weights", samples});
  }
  const TensorId ol =
      b.stacked_linear(cq, p + ".cross_attn.sampling_offsets_and_attention_weights", ol_parts, d, rows);
  // The sampling, one op per stream on its row views, joined in place.
  std::vector<TensorId> cores;
  for (const Stream& s : ss) {
    const TensorId r4 = b.op("reshape", {stream_rows(ref4, s, "ref4")},
                             {{"shape", std::to_string(s.rows) + ",1,4"}}, p + "." + s.tag + ".reference");
    cores.push_back(b.msdeform_core(stream_rows(ol, s, "offsets_and_logits"), r4, memory, shapes,
                                    p + ".cross_attn_" + s.tag, d, c.num_feature_levels, heads,
                                    c.hand.n_points, s.rows / t.K));
  }
  const TensorId core = b.concat(cores, 0, p + ".cross_attn.core");
  const TensorId ca = grouped(core, "cross_attn.output_proj", "cross_attn_%.output_proj", d, d);
  const TensorId y = b.stacked_layernorm(ca, p + ".norm_ca", prefixes("norm_ca_%"), d, rows, x);
  const int ffn = c.hand.dim_feedforward;
  const TensorId h = grouped(y, "ffn.linear1", "ffn_%.linear1", ffn, d, "relu");
  const TensorId y2 = grouped(h, "ffn.linear2", "ffn_%.linear2", d, ffn, "none", y);
  x = b.stacked_layernorm(y2, p + ".ffn.norm", prefixes("ffn_%.norm"), d, rows, kNoTensor, out + "_tokens");
  // xy <- sigmoid(inverse_sigmoid(xy) + FFN_R(Q)); w, h stay those of R̃; one box_refine for all rows.
  const TensorId r1 = grouped(x, "ref.layers.0", "ref_%.layers.0", d, d, "relu");
  ref4 = b.op("box_refine", {grouped(r1, "ref.layers.1", "ref_%.layers.1", 2, d), ref4}, {}, out + "_ref4");
  ref_xy = b.op("slice", {ref4}, {{"axis", "1"}, {"start", "0"}, {"length", "2"}}, out + "_ref_xy");
  b.g.keep(x);
  b.g.keep(ref_xy);
}

// The heads of the last layer: J2D relative to the refined 2D references, J3D
// per joint, and the metric scale s = s0 · exp(FFN_s(q_s)).
void hand_heads(ModelBuilder& b, TensorId x, TensorId ref_xy, TensorId instances, const HandTokenLayout& t,
                const ModelConfig& c) {
  const int d = c.hidden_dim, n = t.K * t.joints;
  const TensorId q2d = b.rows(x, t.joint2d_row(0, 0), n, "hand_q2d");
  const TensorId q3d = b.rows(x, t.joint3d_row(0, 0), n, "hand_q3d");
  const TensorId inv = b.op("inverse_sigmoid", {b.rows(ref_xy, t.joint2d_row(0, 0), n, "hand_ref2d")}, {},
                            "hand_ref2d_logit");
  const TensorId j2d = b.op("sigmoid", {b.add(inv, b.mlp(q2d, kHand + ".head_2d", d, d, 2, 3), "hand_j2d_logit")}, {},
                            "hand_j2d");
  const TensorId j3d = b.mlp(q3d, kHand + ".head_3d", d, d, 3, 3, "hand_j3d");
  b.g.keep(j2d);
  b.g.keep(j3d);
  if (c.hand.scale_token == ScaleToken::none) return;
  TensorId feature = kNoTensor;
  if (t.scale_token) feature = b.rows(x, t.scale_row(0), t.K, "hand_qs");
  else feature = b.mlp(instances, kHand + ".scale_mlp", d, d, d, 2);  // independent: an MLP on Q̃
  const TensorId e = b.op("exp", {b.mlp(feature, kHand + ".head_s", d, d, 1, 3)}, {}, "hand_scale_ratio");
  const TensorId s0 = b.constant("scale_prior", host_tensor({1}, {float(c.hand.scale_prior_m)}));
  b.g.keep(b.op("mul", {e, s0}, {}, "hand_scale"));
}

}  // namespace

HandTokenLayout hand_token_layout(const ModelConfig& c, int K) {
  HandTokenLayout t;
  t.K = K;
  t.scale_token = c.hand.has_scale_token();
  t.joints = c.hand.num_joints;
  return t;
}

Graph build_hand_decoder_graph(const Model& m, const DetectorLevels& lv, int K) {
  if (K <= 0) throw Error("hand decoder: needs at least one hand");
  const ModelConfig& c = m.config();
  const int d = c.hidden_dim;
  const HandTokenLayout t = hand_token_layout(c, K);
  Graph g;
  ModelBuilder b(g, m);
  const TensorId memory = g.input("memory", {lv.tokens(), d});
  TensorId x = g.input("tokens", {t.rows(), d});
  TensorId ref_xy = g.input("ref_xy", {t.rows(), 2});
  const TensorId ref_wh = g.input("ref_wh", {t.rows(), 2});
  const TensorId instances =
      c.hand.scale_token == ScaleToken::independent ? g.input("instances", {K, d}) : kNoTensor;
  const TensorId shapes = b.constant("level_shapes", level_shapes_tensor(lv));
  const HandMajor hm{b.constant("hand_major_rows", hand_major_rows(t, false)),
                     b.constant("stream_major_rows", hand_major_rows(t, true)),
                     b.constant("hand_attention_mask", self_attention_mask(t, c.hand.scale_token))};
  // The joint embeddings are part of the architecture; the tokens they build
  // arrive as the "tokens" input (hand_decoder_inputs).
  m.weight(kHand + ".embed_2d", {t.joints, d});
  m.weight(kHand + ".embed_3d", {t.joints, d});
  TensorId ref4 = b.concat({ref_xy, ref_wh}, 1, "hand_reference");
  for (int i = 0; i < c.hand.layers; ++i)
    hand_decoder_layer(b, x, ref4, ref_xy, memory, shapes, hm, kHand + ".layers." + std::to_string(i), t, c,
                       "hand_layer" + std::to_string(i));
  hand_heads(b, x, ref_xy, instances, t, c);
  return g;
}

HandDecoderInputs hand_decoder_inputs(const Model& m, const HostTensor& instances,
                                      const HostTensor& references) {
  const ModelConfig& c = m.config();
  const int d = c.hidden_dim, K = int(instances.dim(0));
  const HandTokenLayout t = hand_token_layout(c, K);
  const HostTensor e2d = m.weight(kHand + ".embed_2d", {t.joints, d});
  const HostTensor e3d = m.weight(kHand + ".embed_3d", {t.joints, d});
  HandDecoderInputs in;
  in.tokens = HostTensor({t.rows(), d});
  in.ref_xy = HostTensor({t.rows(), 2});
  in.ref_wh = HostTensor({t.rows(), 2});
  in.instances = instances;
  auto put = [&](int row, int k, const float* embed) {
    for (int j = 0; j < d; ++j)
      in.tokens.f32()[int64_t(row) * d + j] = instances.f32()[int64_t(k) * d + j] + (embed ? embed[j] : 0.f);
    for (int j = 0; j < 2; ++j) {
      in.ref_xy.f32()[row * 2 + j] = references.f32()[k * 4 + j];
      in.ref_wh.f32()[row * 2 + j] = references.f32()[k * 4 + 2 + j];
    }
  };
  for (int k = 0; k < K; ++k) {
    if (t.scale_token) put(t.scale_row(k), k, nullptr);
    for (int j = 0; j < t.joints; ++j) {
      put(t.joint2d_row(k, j), k, e2d.f32() + int64_t(j) * d);
      put(t.joint3d_row(k, j), k, e3d.f32() + int64_t(j) * d);
    }
  }
  return in;
}

}  // namespace scalehp
