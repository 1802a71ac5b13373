#pragma once
// The vocabulary the model graphs are written in: weights by checkpoint name,
// and the layers of the public Grounding DINO / ScaleHP code (Linear, LayerNorm,
// an MLP, nn.MultiheadAttention, MSDeformAttn, the post-norm FFN) as graph nodes.
// Every tensor is 2-D row-major [tokens, channels] unless said otherwise.
#include <map>
#include <string>
#include <vector>

#include "graph.h"
#include "model.h"

namespace scalehp {

class ModelBuilder {
 public:
  ModelBuilder(Graph& graph, const Model& model) : g(graph), m(model) {}

  Graph& g;
  const Model& m;

  // The weight `name` of the model file with this shape, added once.
  TensorId w(const std::string& name, const Shape& shape);
  // A tensor computed on the host at build time (positions, masks, slices of
  // weights), added once under `name`.
  TensorId constant(const std::string& name, HostTensor value);

  // A node named `name`; a name used before gets "#2", "#3", ... (a head
  // shared across layers appears once per use).
  TensorId op(const std::string& op, const std::vector<TensorId>& in, const Attrs& attrs, const std::string& name);
  TensorId add(TensorId a, TensorId b, const std::string& name) { return op("add", {a, b}, {}, name); }

  // nn.Linear `prefix` (in -> out); `act` none|relu|gelu; `residual` added after.
  TensorId linear(TensorId x, const std::string& prefix, int in, int out, const std::string& act = "none",
                  TensorId residual = kNoTensor, bool bias = true, const std::string& name = "");
  // nn.LayerNorm `prefix` over `dim` of x (+ residual first).
  TensorId layernorm(TensorId x, const std::string& prefix, int dim, TensorId residual = kNoTensor,
                     const std::string& name = "");
  // The MLP of Grounding DINO: `layers` linears `prefix`.layers.N with ReLU between.
  TensorId mlp(TensorId x, const std::string& prefix, int in, int hidden, int out, int layers,
               const std::string& name = "");
  // nn.MultiheadAttention `prefix` (packed in_proj_weight split into q, k, v;
  // into [q; k] and v where q and k are the same tensor).
  // `mask` [Lq, Lk] is additive (0 or -1e9), or kNoTensor.
  // `batch` independent sequences stacked along the rows of q, k and v share
  // one mask [Lq, Lk].
  TensorId mha(TensorId q, TensorId k, TensorId v, const std::string& prefix, int d, int heads,
               TensorId mask = kNoTensor, int batch = 1);
  // MSDeformAttn `prefix`: query [Lq, d], reference [Lq, 1 or L, 2 or 4],
  // value input [S, d], level shapes [L, 2] int32. `queries`: the rows of one
  // sequence of the batch that query stacks (0: all Lq), which decides
  // whether the input is sampled and value_proj applied after
  // (msdeform_projects_after); per hand, so that hand decoders built for
  // different hand counts decide alike and share value_proj's device copy.
  TensorId msdeform(TensorId query, TensorId reference, TensorId input, TensorId shapes,
                    const std::string& prefix, int d, int levels, int heads, int points, int64_t queries = 0);
  // MSDeformAttn's sampling from one tensor of offsets, then logits, per row
  // ([Lq, 3·M·L·P]), without output_proj: msdeform_sample on value_proj's
  // output or msdeform_sample_proj on the input (see msdeform).
  TensorId msdeform_core(TensorId offsets_logits, TensorId reference, TensorId input, TensorId shapes,
                         const std::string& prefix, int d, int levels, int heads, int points,
                         int64_t queries = 0);
  // Linears whose weights and biases are stacked row-wise into the graph
  // constants `name`.weight / `name`.bias (part i: `prefix`.weight [out, in]).
  // Without `rows`: one linear, every part's outputs side by side in each
  // row. With `rows`, the row counts of G groups: a linear_groups in which
  // row group i takes the i-th G-th of the stacked weights (the parts, in
  // order, must split into G equal runs).
  struct LinearPart {
    std::string prefix;
    int64_t out;
  };
  TensorId stacked_linear(TensorId x, const std::string& name, const std::vector<LinearPart>& parts, int in,
                          const std::vector<int64_t>& rows = {}, const std::string& act = "none",
                          TensorId residual = kNoTensor);
  // One layernorm over consecutive row groups (`rows`), group i with the
  // nn.LayerNorm `prefixes[i]` (weights stacked into `name`.weight / .bias),
  // output `out` (default `name`.out).
  TensorId stacked_layernorm(TensorId x, const std::string& name, const std::vector<std::string>& prefixes,
                             int dim, const std::vector<int64_t>& rows, TensorId residual = kNoTensor,
                             const std::string& out = "");
  // Post-norm FFN: norm(x + linear2(relu(linear1(x)))).
  TensorId ffn(TensorId x, const std::string& linear1, const std::string& linear2, const std::string& norm, int d,
               int hidden, const std::string& name = "");
  // Rows [start, start+length) of a 2-D tensor.
  TensorId rows(TensorId x, int64_t start, int64_t length, const std::string& name);
  // 2-D tensors stacked along rows (axis 0) or columns (axis 1).
  TensorId concat(const std::vector<TensorId>& parts, int axis, const std::string& name);

 private:
  std::map<std::string, int> uses_;
};

// Float tensors made on the host.
HostTensor host_tensor(const Shape& shape, const std::vector<float>& values);
// Rows [r0, r0+n) of a 2-D float tensor.
HostTensor host_rows(const HostTensor& t, int64_t r0, int64_t n);

// Additive masks hold this for "blocked" (PyTorch uses -inf; exp() of either is 0).
constexpr float kBlocked = -1e9f;

// The rows attribute of linear_groups and layernorm: "2,42,42".
std::string row_counts(const std::vector<int64_t>& rows);

}  // namespace scalehp
