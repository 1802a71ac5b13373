#include "model_builder.h"

#include <algorithm>
#include <cstring>

#include "error.h"
#include "msdeform_attn.h"

namespace scalehp {

HostTensor host_tensor(const Shape& shape, const std::vector<float>& values) {
  HostTensor t(shape);
  if (int64_t(values.size()) != t.numel()) throw Error("host_tensor: " + std::to_string(values.size()) +
                                                       " values for shape " + shape_str(shape));
  std::memcpy(t.f32(), values.data(), values.size() * sizeof(float));
  return t;
}

HostTensor host_rows(const HostTensor& t, int64_t r0, int64_t n) {
  const int64_t cols = t.numel() / t.dim(0);
  Shape s = t.shape;
  s[0] = n;
  HostTensor out(s);
  std::memcpy(out.f32(), t.f32() + r0 * cols, size_t(n * cols) * sizeof(float));
  return out;
}

TensorId ModelBuilder::w(const std::string& name, const Shape& shape) {
  if (g.has(name)) {
    const TensorId t = g.find(name);
    if (g.tensor(t).shape != shape)
      throw Error("model graph asks for " + name + " as " + shape_str(shape) + " and as " +
                  shape_str(g.tensor(t).shape));
    return t;
  }
  return g.weight(name, m.weight(name, shape));
}

TensorId ModelBuilder::constant(const std::string& name, HostTensor value) {
  if (g.has(name)) return g.find(name);
  return g.weight(name, std::move(value));
}

TensorId ModelBuilder::op(const std::string& op, const std::vector<TensorId>& in, const Attrs& attrs,
                           const std::string& name) {
  std::string n = name;
  if (!n.empty() && g.has(n)) {
    int& k = uses_[name];
    do n = name + "#" + std::to_string(++k + 1);
    while (g.has(n));
  }
  return g.add1(op, in, attrs, n);
}

TensorId ModelBuilder::rows(TensorId x, int64_t start, int64_t length, const std::string& name) {
  return op("slice", {x}, {{"axis", "0"}, {"start", std::to_string(start)}, {"length", std::to_string(length)}}, name);
}

TensorId ModelBuilder::concat(const std::vector<TensorId>& parts, int axis, const std::string& name) {
  if (parts.size() == 1) return parts[0];
  // concat takes up to four inputs: longer lists are joined four at a time.
  std::vector<TensorId> level = parts;
  while (level.size() > 1) {
    std::vector<TensorId> next;
    for (size_t i = 0; i < level.size(); i += 4) {
      std::vector<TensorId> in(level.begin() + long(i), level.begin() + long(std::min(level.size(), i + 4)));
      if (in.size() == 1) {
        next.push_back(in[0]);
        continue;
      }
      while (in.size() < 4) in.push_back(kNoTensor);
      next.push_back(op("concat", in, {{"axis", std::to_string(axis)}}, level.size() <= 4 ? name : name + ".part"));
    }
    level = next;
  }
  return level[0];
}

TensorId ModelBuilder::linear(TensorId x, const std::string& prefix, int in, int out, const std::string& act,
                              TensorId residual, bool bias, const std::string& name) {
  const TensorId wt = w(prefix + ".weight", {out, in});
  const TensorId b = bias ? w(prefix + ".bias", {out}) : kNoTensor;
  return op("linear", {x, wt, b, residual}, {{"act", act}}, name.empty() ? prefix + ".out" : name);
}

TensorId ModelBuilder::layernorm(TensorId x, const std::string& prefix, int dim, TensorId residual,
                                 const std::string& name) {
  return op("layernorm", {x, w(prefix + ".weight", {dim}), w(prefix + ".bias", {dim}), residual}, {},
            name.empty() ? prefix + ".out" : name);
}

TensorId ModelBuilder::mlp(TensorId x, const std::string& prefix, int in, int hidden, int out, int layers,
                           const std::string& name) {
  for (int i = 0; i < layers; ++i) {
    const bool last = i == layers - 1;
    x = linear(x, prefix + ".layers." + std::to_string(i), i == 0 ? in : hidden, last ? out : hidden,
               last ? "none" : "relu", kNoTensor, true, last ? name : "");
  }
  return x;
}

TensorId ModelBuilder::mha(TensorId q, TensorId k, TensorId v, const std::string& prefix, int d, int heads,
                           TensorId mask, int batch) {
  // nn.MultiheadAttention packs the three input projections as rows
  // [q; k; v] of in_proj_weight [3d, d]; the engine's linear takes them apart.
  const HostTensor packed_w = m.weight(prefix + ".in_proj_weight", {3 * d, d});
  const HostTensor packed_b = m.weight(prefix + ".in_proj_bias", {3 * d});
  // The linear with parts [first, first + count) of the three.
  auto proj = [&](TensorId x, int first, int count, const char* tag) {
    const std::string p = prefix + "." + tag;
    const TensorId wt = constant(p + ".weight", host_rows(packed_w, int64_t(first) * d, int64_t(count) * d));
    const TensorId b = constant(p + ".bias", host_rows(packed_b, int64_t(first) * d, int64_t(count) * d));
    return op("linear", {x, wt, b, kNoTensor}, {{"act", "none"}}, p + ".out");
  };
  TensorId Q, K = kNoTensor;
  if (q == k) {
    // Self-attention: q and k read the same tensor, so one linear with rows
    // [q; k] gives each row's q, then its k, which attention reads in place.
    Q = proj(q, 0, 2, "qk_proj");
  } else {
    Q = proj(q, 0, 1, "q_proj");
    K = proj(k, 1, 1, "k_proj");
  }
  const TensorId V = proj(v, 2, 1, "v_proj");
  const TensorId o = op("attention", {Q, K, V, mask},
                        {{"heads", std::to_string(heads)}, {"batch", std::to_string(batch)}}, prefix + ".attn");
  return linear(o, prefix + ".out_proj", d, d);
}

namespace {

// Tensors of one trailing shape laid end to end along their first dimension.
HostTensor stack_rows(const std::vector<HostTensor>& parts) {
  Shape shape = parts.at(0).shape;
  shape[0] = 0;
  for (const HostTensor& p : parts) shape[0] += p.dim(0);
  HostTensor t(shape);
  float* dst = t.f32();
  for (const HostTensor& p : parts) dst = std::copy(p.f32(), p.f32() + p.numel(), dst);
  return t;
}

}  // namespace

std::string row_counts(const std::vector<int64_t>& rows) {
  std::string counts;
  for (int64_t n : rows) counts += (counts.empty() ? "" : ",") + std::to_string(n);
  return counts;
}

TensorId ModelBuilder::stacked_linear(TensorId x, const std::string& name,
                                      const std::vector<LinearPart>& parts, int in,
                                      const std::vector<int64_t>& rows, const std::string& act,
                                      TensorId residual) {
  std::vector<HostTensor> ws, bs;
  for (const LinearPart& part : parts) {
    ws.push_back(m.weight(part.prefix + ".weight", {part.out, in}));
    bs.push_back(m.weight(part.prefix + ".bias", {part.out}));
  }
  const TensorId w_id = constant(name + ".weight", stack_rows(ws));
  const TensorId b_id = constant(name + ".bias", stack_rows(bs));
  if (rows.empty()) return op("linear", {x, w_id, b_id, residual}, {{"act", act}}, name + ".out");
  return op("linear_groups", {x, w_id, b_id, residual}, {{"act", act}, {"rows", row_counts(rows)}},
            name + ".out");
}

TensorId ModelBuilder::stacked_layernorm(TensorId x, const std::string& name,
                                         const std::vector<std::string>& prefixes, int dim,
                                         const std::vector<int64_t>& rows, TensorId residual,
                                         const std::string& out) {
  std::vector<HostTensor> gammas, betas;
  for (const std::string& prefix : prefixes) {
    gammas.push_back(m.weight(prefix + ".weight", {dim}));
    betas.push_back(m.weight(prefix + ".bias", {dim}));
  }
  return op("layernorm",
            {x, constant(name + ".weight", stack_rows(gammas)), constant(name + ".bias", stack_rows(betas)),
             residual},
            {{"rows", row_counts(rows)}}, out.empty() ? name + ".out" : out);
}

TensorId ModelBuilder::msdeform(TensorId query, TensorId reference, TensorId input, TensorId shapes,
                                const std::string& prefix, int d, int levels, int heads, int points,
                                int64_t queries) {
  const int samples = heads * levels * points;
  // sampling_offsets and attention_weights read the same query: one linear
  // with their rows stacked gives each row's offsets, then its logits, which
  // the sampling ops read in place (logits absent).
  const TensorId offsets = stacked_linear(
      query, prefix + ".sampling_offsets_and_attention_weights",
      {{prefix + ".sampling_offsets", 2 * samples}, {prefix + ".attention_weights", samples}}, d);
  const TensorId core =
      msdeform_core(offsets, reference, input, shapes, prefix, d, levels, heads, points, queries);
  return linear(core, prefix + ".output_proj", d, d);
}

TensorId ModelBuilder::msdeform_core(TensorId offsets_logits, TensorId reference, TensorId input,
                                     TensorId shapes, const std::string& prefix, int d, int levels, int heads,
                                     int points, int64_t queries) {
  const Attrs attrs{{"heads", std::to_string(heads)}, {"points", std::to_string(points)}};
  const std::string vp = prefix + ".value_proj";
  // Few queries on a large memory (the hand decoder, the detector decoder):
  // sample the input and apply value_proj to the samples (kernels/msdeform_attn.h).
  if (queries <= 0) queries = g.tensor(offsets_logits).shape[0];
  if (msdeform_projects_after(queries, heads, g.tensor(input).shape[0], d, int64_t(levels) * points))
    return op("msdeform_sample_proj",
              {input, shapes, offsets_logits, kNoTensor, reference, w(vp + ".weight", {d, d}),
               w(vp + ".bias", {d})},
              attrs, prefix + ".core");
  const TensorId value = linear(input, vp, d, d);
  return op("msdeform_sample", {value, shapes, offsets_logits, kNoTensor, reference}, attrs,
            prefix + ".core");
}

TensorId ModelBuilder::ffn(TensorId x, const std::string& linear1, const std::string& linear2,
                           const std::string& norm, int d, int hidden, const std::string& name) {
  const TensorId h = linear(x, linear1, d, hidden, "relu");
  const TensorId y = linear(h, linear2, hidden, d, "none", x);
  return layernorm(y, norm, d, kNoTensor, name);
}

}  // namespace scalehp
