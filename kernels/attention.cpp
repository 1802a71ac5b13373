// attention: Eigen reference (unfused) and the fused Vulkan dispatch.
#include "attention.h"

#include <cmath>
#include <cstring>
#include <limits>
#include <string>

#include "dispatch_grid.h"
#include "error.h"
#include "op.h"
#include "parallel.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {

AttentionShape attention_shape(const ConstRowsRef& q, const ConstRowsRef& k, const ConstRowsRef& v, int heads,
                               const RowMatrix* mask) {
  if (heads <= 0) throw InputError("attention: heads must be positive");
  if (q.cols() % heads != 0)
    throw InputError("attention: q has " + std::to_string(q.cols()) +
                     " columns, not a multiple of heads=" + std::to_string(heads));
  if (k.cols() != q.cols() || v.cols() != q.cols())
    throw InputError("attention: q, k and v must have the same number of columns (H*D)");
  if (k.rows() != v.rows()) throw InputError("attention: k and v must have the same number of rows (Lk)");
  if (q.rows() == 0 || k.rows() == 0) throw InputError("attention: empty q or k");
  AttentionShape s{int(q.rows()), int(k.rows()), heads, int(q.cols() / heads), false};
  if (mask) {
    if (mask->cols() != s.Lk || (mask->rows() != s.Lq && mask->rows() != Eigen::Index(s.Lq) * heads))
      throw InputError("attention: mask must be [Lq, Lk] = [" + std::to_string(s.Lq) + ", " +
                       std::to_string(s.Lk) + "] or [heads*Lq, Lk], got [" + std::to_string(mask->rows()) +
                       ", " + std::to_string(mask->cols()) + "]");
    s.mask_per_head = mask->rows() != s.Lq || heads == 1;
  }
  return s;
}

void softmax_rows_inplace(RowMatrix& s) {
  for (Eigen::Index i = 0; i < s.rows(); ++i) {
    const float m = s.row(i).maxCoeff();
    if (m == -std::numeric_limits<float>::infinity()) {
      s.row(i).setZero();
      continue;
    }
    s.row(i) = (s.row(i).array() - m).exp();
    s.row(i) /= s.row(i).sum();
  }
}

void attention_reference(const ConstRowsRef& q, const ConstRowsRef& k, const ConstRowsRef& v, int heads,
                         const RowMatrix* mask, RowsRef out) {
  const AttentionShape s = attention_shape(q, k, v, heads, mask);
  if (out.rows() != s.Lq || out.cols() != q.cols())
    throw InputError("attention: the output must be [Lq, H*D] = [" + std::to_string(s.Lq) + ", " +
                     std::to_string(q.cols()) + "]");
  const float scale = 1.0f / std::sqrt(float(s.head_dim));
  // Heads on every core: each writes only its own columns.
  parallel_for(heads, 4.0 * double(s.Lq) * s.Lk * q.cols(), [&](int64_t h0, int64_t h1) {
    for (int64_t h = h0; h < h1; ++h) {
      const Eigen::Index c0 = Eigen::Index(h) * s.head_dim;
      RowMatrix scores = (q.middleCols(c0, s.head_dim) * k.middleCols(c0, s.head_dim).transpose()) * scale;
      if (mask) scores += s.mask_per_head ? RowMatrix(mask->middleRows(Eigen::Index(h) * s.Lq, s.Lq)) : *mask;
      softmax_rows_inplace(scores);
      out.middleCols(c0, s.head_dim) = scores * v.middleCols(c0, s.head_dim);
    }
  });
}

RowMatrix attention_reference(const RowMatrix& q, const RowMatrix& k, const RowMatrix& v, int heads,
                              const RowMatrix* mask) {
  RowMatrix out(q.rows(), q.cols());
  attention_reference(q, k, v, heads, mask, out);
  return out;
}

namespace {

// Shapes of one attention node: batch B of independent sequences,
// q [B·Lq, H·D], k and v [B·Lk, H·D], mask [Lq, Lk] or [H, Lq, Lk] (shared by the batch).
struct Dims {
  int64_t B, Lq, Lk, H, D;
  int mask_mode;  // 0 none, 1 shared by the heads, 2 per head
  bool packed;    // k absent: q is [B*L, 2*H*D], each row's q then its k (self-attention)
};

Dims dims_of(const OpDef& def, const std::vector<Shape>& in, const Attrs& attrs) {
  const int64_t H = attrs.i("heads"), B = attrs.i("batch");
  if (H <= 0) throw InputError("attention: heads must be positive");
  if (B <= 0) throw InputError("attention: batch must be positive");
  const bool packed = in[1].empty();
  if (packed) {
    const Shape& v = in[2];
    if (v.size() != 2 || v[0] % B != 0 || v[0] == 0 || v[1] % H != 0)
      shape_error(def, 2, v, "[B*L, H*D] with H*D a multiple of heads=" + std::to_string(H));
    if (in[0] != Shape{v[0], 2 * v[1]})
      shape_error(def, 0, in[0],
                  "[B*L, 2*H*D] (each row's q, then its k, where k is absent) with v " + shape_str(v));
  } else {
    for (size_t i = 0; i < 3; ++i)
      if (in[i].size() != 2 || in[i][1] != in[0][1] || in[i][0] % B != 0 || in[i][0] == 0)
        shape_error(def, i, in[i],
                    "[B*L, H*D] with the same H*D for q, k and v (B=" + std::to_string(B) + ")");
    if (in[0][1] % H != 0)
      shape_error(def, 0, in[0], "[B*Lq, H*D] with H*D a multiple of heads=" + std::to_string(H));
    if (in[2][0] != in[1][0]) shape_error(def, 2, in[2], "[B*Lk, H*D] like k " + shape_str(in[1]));
  }
  Dims d{B, in[0][0] / B, in[2][0] / B, H, in[2][1] / H, 0, packed};
  const Shape& m = in[3];
  if (!m.empty()) {
    if (m == Shape{d.Lq, d.Lk})
      d.mask_mode = 1;
    else if (m == Shape{H, d.Lq, d.Lk})
      d.mask_mode = 2;
    else
      shape_error(def, 3, m,
                  "[Lq, Lk] = [" + std::to_string(d.Lq) + "," + std::to_string(d.Lk) + "] or [H, Lq, Lk]");
  }
  return d;
}

void attention_cpu(CpuArgs& a) {
  const OpDef& def = get_op("attention");
  const std::vector<Shape> shapes = input_shapes(a);
  const Dims d = dims_of(def, shapes, a.attrs);
  const int64_t HD = d.H * d.D;
  RowMatrix mask;
  if (d.mask_mode) mask = as_matrix(*a.in[3], d.mask_mode == 2 ? d.H * d.Lq : d.Lq, d.Lk);
  // q, k, v and the output read and written in place, as [rows, HD] views
  // with their row strides (2·HD where k follows q in one row): copies of
  // them cost more than the attention itself when Lk is a few text tokens.
  using Strided = Eigen::Map<const RowMatrix, 0, Eigen::OuterStride<>>;
  const int64_t stride = d.packed ? 2 * HD : HD;
  const Strided qs(a.in[0]->f32(), d.B * d.Lq, HD, Eigen::OuterStride<>(stride));
  const Strided ks(d.packed ? a.in[0]->f32() + HD : a.in[1]->f32(), d.B * d.Lk, HD,
                   Eigen::OuterStride<>(stride));
  const Strided vs(a.in[2]->f32(), d.B * d.Lk, HD, Eigen::OuterStride<>(HD));
  Eigen::Map<RowMatrix> out(a.out[0]->f32(), d.B * d.Lq, HD);
  for (int64_t b = 0; b < d.B; ++b)
    attention_reference(qs.middleRows(b * d.Lq, d.Lq), ks.middleRows(b * d.Lk, d.Lk),
                        vs.middleRows(b * d.Lk, d.Lk), int(d.H), d.mask_mode ? &mask : nullptr,
                        out.middleRows(b * d.Lq, d.Lq));
}

struct AttentionPush {
  int32_t Lq, Lk, heads;
  float scale;
  int32_t q_row4, k_row4, k_col4;  // texels per q and k row; k's first texel in its row
  int32_t splits, k_chunk;         // key splits, keys per split
};

struct MergePush {
  int32_t rows, Lq, heads, splits, row4, head4;
};

// Queries per invocation: 8 amortizes each K/V texel over 8 queries (the
// design measured in PERF_NOTES.md). Measured at sequence 1000 on lavapipe,
// alternating variants in one process: 16 per invocation was 1.3x slower, 4
// was 1.2-1.4x slower, and splitting the keys over the subgroup's lanes (a
// subgroupAdd merge at the end, 8x fewer K/V fetches) was 1.4-1.8x slower:
// the kernel is bound by its arithmetic, not by the texel fetches.
constexpr int kQueriesPerInvocation = 8;
// ... or fewer where there are fewer queries (4 text tokens): a lane's tile of
// QPI queries computes every row of it, the tail's too.
int queries_per_invocation(const Dims& d) {
  int q = kQueriesPerInvocation;
  while (q > 1 && q / 2 >= d.Lq) q /= 2;
  return q;
}
constexpr int kKeysPerBlock = 4;  // the shader's KB
constexpr uint32_t kWorkgroup = 8;

// How the keys are split over invocations (attention.comp, SPLIT).
struct KeySplit {
  int64_t splits = 1, chunk = 0;
};

KeySplit key_split(const Dims& d) {
  // llvmpipe stops every loop of an invocation after 65535 iterations in all
  // (LP_MAX_TGSI_LOOP_ITERATIONS, shared by the shader's loops): a block of KB
  // keys runs the key loop once and, where the head is too long for NIR to
  // unroll them, two loops over its D/4 texels. A chunk stays within a quarter
  // of the limit, counting those loops whether unrolled or not.
  const int64_t per_block = 4 + 2 * (d.D / 4);
  const int64_t limit_chunk = std::max<int64_t>(kKeysPerBlock, 16384 / per_block * kKeysPerBlock);
  KeySplit k;
  k.splits = (d.Lk + limit_chunk - 1) / limit_chunk;
  // Few query blocks over many keys (the encoder's text tokens reading every
  // image token) would leave most of the device idle: split the keys until
  // there are ~512 invocations, in chunks of at least 128 keys.
  const int64_t invocations = ceil_div(d.Lq, queries_per_invocation(d)) * d.H * d.B;
  const int64_t wanted = std::min<int64_t>((d.Lk + 127) / 128, (512 + invocations - 1) / invocations);
  k.splits = std::max(k.splits, wanted);
  k.chunk = (d.Lk + k.splits - 1) / k.splits;
  k.chunk = (k.chunk + kKeysPerBlock - 1) / kKeysPerBlock * kKeysPerBlock;  // whole blocks but the last
  k.splits = (d.Lk + k.chunk - 1) / k.chunk;
  return k;
}

// The partial outputs of a split: [B·splits·Lq, H·D] floats, then (m, l)
// [B·splits·Lq, H] (16-byte aligned offsets).
uint64_t partial_bytes(const Dims& d, const KeySplit& k) {
  return uint64_t(d.B * k.splits * d.Lq * d.H * d.D) * 4;
}
uint64_t ml_bytes(const Dims& d, const KeySplit& k) {
  return (uint64_t(d.B * k.splits * d.Lq * d.H) * 8 + 15) / 16 * 16;
}

void attention_vulkan(VulkanArgs& a) {
  const OpDef& def = get_op("attention");
  const std::vector<Shape> shapes = input_shapes(a);
  const Dims d = dims_of(def, shapes, a.attrs);
  if (d.D % 4 != 0 || d.D > 256)
    throw InputError(
        "attention: the Vulkan kernel needs a head dim that is a multiple of 4 and at most 256, got " +
        std::to_string(d.D));
  const KeySplit split = key_split(d);
  const bool splitting = split.splits > 1;
  Kernel& k = a.ctx.kernel({"attention",
                            {Binding::texel_vec4(), Binding::texel_vec4(), Binding::texel_vec4(),
                             Binding::texel_float(), Binding::storage_out(), Binding::storage_out()},
                            sizeof(AttentionPush),
                            {kWorkgroup, uint32_t(d.D), uint32_t(queries_per_invocation(d)),
                             uint32_t(d.mask_mode), uint32_t(kKeysPerBlock), splitting ? 1u : 0u}});
  // Scores are kept in base 2: scale = log2(e)/√D, the mask is multiplied by log2(e) in the shader.
  const int32_t row4 = int32_t(d.H * d.D / 4);
  AttentionPush p{int32_t(d.Lq),
                  int32_t(d.Lk),
                  int32_t(d.H),
                  float(1.4426950408889634 / std::sqrt(double(d.D))),
                  d.packed ? 2 * row4 : row4,
                  d.packed ? 2 * row4 : row4,
                  d.packed ? row4 : 0,
                  int32_t(split.splits),
                  int32_t(splitting ? split.chunk : d.Lk)};
  const BufferRange mask = d.mask_mode ? a.in[3].range : a.in[0].range;  // bound but unread without a mask
  const BufferRange& keys = d.packed ? a.in[0].range : a.in[1].range;
  const uint32_t gx = ceil_div(ceil_div(d.Lq, queries_per_invocation(d)) * split.splits, kWorkgroup);
  if (!splitting) {  // ML bound to the output too, unwritten without SPLIT
    a.seq.dispatch(k, {a.in[0].range, keys, a.in[2].range, mask, a.out[0].range, a.out[0].range}, p, gx,
                   uint32_t(d.H), uint32_t(d.B), a.label);
    return;
  }
  BufferRange part = a.scratch, ml = a.scratch;
  part.size = partial_bytes(d, split);
  ml.offset += part.size;
  ml.size = ml_bytes(d, split);
  a.seq.dispatch(k, {a.in[0].range, keys, a.in[2].range, mask, part, ml}, p, gx, uint32_t(d.H), uint32_t(d.B),
                 a.label + " (key splits)");
  Kernel& merge = a.ctx.kernel({"attention_merge",
                                {Binding::storage_in(), Binding::storage_in(), Binding::storage_out()},
                                sizeof(MergePush),
                                {}});
  const int64_t rows = d.B * d.Lq;
  const MergePush mp{int32_t(rows),         int32_t(d.Lq), int32_t(d.H),
                     int32_t(split.splits), row4,          int32_t(d.D / 4)};
  a.seq.dispatch(merge, {part, ml, a.out[0].range}, mp, ceil_div(row4, 64),
                 uint32_t(std::min<int64_t>(rows, 65535)), ceil_div(rows, 65535), a.label + " (merge)");
}

OpDef make_attention() {
  OpDef d;
  d.name = "attention";
  d.summary = "fused multi-head attention softmax(q k^T/sqrt(D) + mask) v, per head, batch of sequences";
  d.inputs = {{"q", "B*Lq,H*D (B*L,2*H*D without k: q, then k)"},
              {"k", "B*Lk,H*D", DType::F32, true},
              {"v", "B*Lk,H*D"},
              {"mask", "Lq,Lk or H,Lq,Lk", DType::F32, true}};
  d.attrs = {{"heads", "8", "number of heads H"},
             {"batch", "1", "independent sequences B stacked along rows"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& attrs) -> std::vector<Shape> {
    const Dims x = dims_of(get_op("attention"), in, attrs);
    return {{x.B * x.Lq, x.H * x.D}};
  };
  d.cpu = attention_cpu;
  d.vulkan = attention_vulkan;
  d.scratch_bytes = [](const std::vector<Shape>& in, const Attrs& attrs) -> uint64_t {
    const Dims x = dims_of(get_op("attention"), in, attrs);
    const KeySplit k = key_split(x);
    return k.splits > 1 ? partial_bytes(x, k) + ml_bytes(x, k) : 0;
  };
  d.flops = [](const std::vector<Shape>& in, const Attrs& attrs) {
    const Dims x = dims_of(get_op("attention"), in, attrs);
    return 4.0 * double(x.B * x.Lq * x.Lk * x.H * x.D);
  };
  // Masks hold 0 or large negative values, as the model's masks do.
  d.randomize = [](std::vector<HostTensor>& in, const Attrs&, std::mt19937& rng) {
    if (in.size() < 4 || in[3].shape.empty()) return;
    std::uniform_real_distribution<float> u(0.f, 1.f);
    for (int64_t i = 0; i < in[3].numel(); ++i) in[3].f32()[i] = u(rng) < 0.2f ? -100.f : -u(rng);
  };
  d.bench = {
      {"sequence 1000, 8 heads x 32", {{1000, 256}, {1000, 256}, {1000, 256}, {}}, {{"heads", "8"}}},
      {"900 decoder queries, self-attention", {{900, 256}, {900, 256}, {900, 256}, {}}, {{"heads", "8"}}},
      {"43 hand tokens x K=4 hands",
       {{172, 256}, {172, 256}, {172, 256}, {}},
       {{"heads", "8"}, {"batch", "4"}}},
      {"900 queries x 4 text tokens", {{900, 256}, {4, 256}, {4, 256}, {900, 4}}, {{"heads", "8"}}},
      // The encoder's image-text fusion of a 1280×960 image (25500 tokens,
      // 4 text tokens, 4 heads × 256): image to text, and text to image.
      {"fusion, 25500 image tokens to 4 text", {{25500, 1024}, {4, 1024}, {4, 1024}, {}}, {{"heads", "4"}}},
      {"fusion, 4 text tokens to 25500 image",
       {{4, 1024}, {25500, 1024}, {25500, 1024}, {}},
       {{"heads", "4"}}},
  };
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(attention, make_attention());

}  // namespace scalehp
