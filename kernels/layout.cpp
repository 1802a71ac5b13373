// Layout ops the model graphs need between the compute ops: transpose,
// slice, concat and reshape of row-major tensors. Each is a strided 2-D copy
// (shaders/copy2d.comp); the CPU reference is the same copy written plainly.
//
//   transpose  x[R, ...] seen as [R,C] -> [C,R], or that result in `shape`
//              (tokens [H·W, C] <-> maps [C, H, W] in one op); with inner=B,
//              x seen as [R,C,B] -> [C,R,B] (blocks of B moved whole)
//   slice      x[R,C], axis 0: rows [start, start+length); axis 1: columns
//   concat     a, b (, c, d) along axis 0 (rows) or 1 (columns) of 2-D tensors
//   reshape    x -> shape (same element count), a copy
//
// A reshape, and a slice of whole rows (or of one row's columns), are views
// on the Vulkan backend where the offset allows (OpDef::view), and a concat of
// rows has its parts written in place (OpDef::joins): no copy runs.
#include <algorithm>
#include <cstring>
#include <sstream>

#include "error.h"
#include "op.h"
#include "vk_context.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

namespace scalehp {
namespace {

// One strided copy, as both backends execute it, repeated over `batches`.
struct Copy2d {
  int64_t rows, cols;
  int64_t src0, src_rs, src_cs;
  int64_t dst0, dst_rs;
  int64_t batches = 1, src_bs = 0, dst_bs = 0;
};

void copy_cpu(const Copy2d& c, const float* x, float* y) {
  for (int64_t b = 0; b < c.batches; ++b)
    for (int64_t r = 0; r < c.rows; ++r)
      for (int64_t k = 0; k < c.cols; ++k)
        y[c.dst0 + b * c.dst_bs + r * c.dst_rs + k] = x[c.src0 + b * c.src_bs + r * c.src_rs + k * c.src_cs];
}

struct Push {
  uint32_t rows, cols, src0, src_rs, src_cs, dst0, dst_rs, batches, src_bs, dst_bs;
};

void copy_vulkan(VulkanArgs& a, const Copy2d& c, const DeviceTensor& x, const DeviceTensor& y) {
  if (c.rows == 0 || c.cols == 0 || c.batches == 0) return;
  const uint32_t wg = 64;
  Kernel& k = a.ctx.kernel({"copy2d", {Binding::texel_float(), Binding::storage_out()}, sizeof(Push), {wg}});
  Push p{uint32_t(c.rows), uint32_t(c.cols),   uint32_t(c.src0),    uint32_t(c.src_rs), uint32_t(c.src_cs),
         uint32_t(c.dst0), uint32_t(c.dst_rs), uint32_t(c.batches), uint32_t(c.src_bs), uint32_t(c.dst_bs)};
  const uint32_t gx = uint32_t((c.cols + wg - 1) / wg);
  const uint32_t gy = uint32_t(std::min<int64_t>(c.rows, 65535));
  const uint32_t gz = uint32_t(std::min<int64_t>(c.batches, 65535));
  a.seq.dispatch(k, {x.range, y.range}, p, gx, gy, gz, a.label);
}

// A tensor seen as [rows, cols]: a 1-D tensor is one row.
void as_2d(const Shape& s, int64_t* rows, int64_t* cols) {
  *cols = s.empty() ? 1 : s.back();
  *rows = *cols == 0 ? 0 : numel(s) / *cols;
}

// ---- transpose

Shape parse_shape(const std::string& text) {
  Shape s;
  std::stringstream in(text);
  std::string part;
  while (std::getline(in, part, ',')) {
    size_t used = 0;
    int64_t v = -1;
    try {
      v = std::stoll(part, &used);
    } catch (...) {
      used = 0;
    }
    if (used == 0 || used != part.size() || v < 0) throw InputError("reshape: shape=" + text + " is not a list of sizes");
    s.push_back(v);
  }
  if (s.empty()) throw InputError("reshape: shape is empty");
  return s;
}

Copy2d transpose_copy(const Shape& x, const Attrs& at) {
  const int64_t B = at.i("inner"), R = x[0], C = numel(x) / x[0] / B;
  if (B == 1) return {C, R, 0, 1, C, 0, R};  // y[c, r] = x[r, c]
  // y[c, r, :] = x[r, c, :]: one batch per r, rows c, columns the block.
  Copy2d k{C, B, 0, B, 1, 0, R * B};
  k.batches = R, k.src_bs = C * B, k.dst_bs = B;
  return k;
}

OpDef make_transpose() {
  OpDef d;
  d.name = "transpose";
  d.summary =
      "y[c,r] = x[r,c] of x seen as [R, C] (C = the product of the trailing dims), or "
      "y[c,r,:] = x[r,c,:] of x seen as [R, C, inner]";
  d.inputs = {{"x", "R,..."}};
  d.attrs = {
      {"shape", "auto", "output shape, or auto for [C,R] ([C,R,inner]); same element count"},
      {"inner", "1", "elements moved as one block B (x seen as [R, C, B]); divides the trailing dims"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& at) {
    const OpDef& def = *find_op("transpose");
    if (in[0].size() < 2 || in[0][0] == 0) shape_error(def, 0, in[0], "[R, ...] with R > 0");
    const int64_t B = at.i("inner"), rest = numel(in[0]) / in[0][0];
    if (B < 1 || rest % B != 0)
      throw InputError("transpose: inner=" + std::to_string(B) + " does not divide the " +
                       std::to_string(rest) + " trailing elements of " + shape_str(in[0]));
    Shape y = B == 1 ? Shape{rest, in[0][0]} : Shape{rest / B, in[0][0], B};
    if (at.str("shape") != "auto") {
      Shape want = parse_shape(at.str("shape"));
      if (numel(want) != numel(y)) shape_error(def, 0, in[0], "as many elements as " + shape_str(want));
      y = want;
    }
    return std::vector<Shape>{y};
  };
  d.cpu = [](CpuArgs& a) {
    copy_cpu(transpose_copy(a.in[0]->shape, a.attrs), a.in[0]->f32(), a.out[0]->f32());
  };
  d.vulkan = [](VulkanArgs& a) { copy_vulkan(a, transpose_copy(a.in[0].shape, a.attrs), a.in[0], a.out[0]); };
  d.bench = {{"encoder memory to channels", {{19200, 256}}, {}}};
  return d;
}

// ---- slice

Copy2d slice_copy(const Shape& x, const Attrs& at) {
  int64_t R, C;
  as_2d(x, &R, &C);
  const int64_t start = at.i("start"), len = at.i("length");
  if (at.i("axis") == 0) return {len, C, start * C, C, 1, 0, C};
  return {R, len, start, C, 1, 0, len};
}

OpDef make_slice() {
  OpDef d;
  d.name = "slice";
  d.summary = "rows (axis 0) or columns (axis 1) [start, start+length) of a 2-D tensor";
  d.inputs = {{"x", "R,C"}};
  d.attrs = {{"axis", "0", "0 rows | 1 columns"}, {"start", "0", "first row or column"},
             {"length", "", "rows or columns kept"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& at) {
    const OpDef& def = *find_op("slice");
    if (in[0].size() != 2) shape_error(def, 0, in[0], "[R,C]");
    const int64_t axis = at.i("axis"), start = at.i("start"), len = at.i("length");
    if (axis != 0 && axis != 1) throw InputError("slice: axis=" + std::to_string(axis) + " must be 0 or 1");
    const int64_t n = in[0][size_t(axis)];
    if (start < 0 || len < 0 || start + len > n)
      throw InputError("slice: [" + std::to_string(start) + ", " + std::to_string(start + len) +
                       ") is outside axis " + std::to_string(axis) + " of " + shape_str(in[0]));
    Shape y = in[0];
    y[size_t(axis)] = len;
    return std::vector<Shape>{y};
  };
  d.cpu = [](CpuArgs& a) { copy_cpu(slice_copy(a.in[0]->shape, a.attrs), a.in[0]->f32(), a.out[0]->f32()); };
  d.vulkan = [](VulkanArgs& a) { copy_vulkan(a, slice_copy(a.in[0].shape, a.attrs), a.in[0], a.out[0]); };
  // Rows of a row-major matrix are contiguous; columns only of a single row.
  d.view = [](const std::vector<Shape>& in, const Attrs& at) -> int64_t {
    if (at.i("axis") == 0) return at.i("start") * in[0][1];
    return in[0][0] == 1 ? at.i("start") : -1;
  };
  return d;
}

// ---- concat

// The copy that places input `i` (shape s) into the output at `offset` along the axis.
Copy2d concat_copy(const Shape& s, int64_t axis, int64_t offset, const Shape& y) {
  const int64_t R = s[0], C = s[1];
  if (axis == 0) return {R, C, 0, C, 1, offset * C, C};
  return {R, C, 0, C, 1, offset, y[1]};
}

OpDef make_concat() {
  OpDef d;
  d.name = "concat";
  d.summary = "2-D tensors joined along axis 0 (rows) or 1 (columns)";
  d.inputs = {{"a", "R,C"}, {"b", "R,C"}, {"c", "R,C", DType::F32, true}, {"d", "R,C", DType::F32, true}};
  d.attrs = {{"axis", "0", "0 rows | 1 columns"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& at) {
    const OpDef& def = *find_op("concat");
    const int64_t axis = at.i("axis");
    if (axis != 0 && axis != 1) throw InputError("concat: axis=" + std::to_string(axis) + " must be 0 or 1");
    Shape y = in[0];
    if (y.size() != 2) shape_error(def, 0, y, "[R,C]");
    for (size_t i = 1; i < in.size(); ++i) {
      if (in[i].empty()) continue;
      const size_t other = axis == 0 ? 1 : 0;
      if (in[i].size() != 2 || in[i][other] != y[other])
        shape_error(def, i, in[i], axis == 0 ? "[*," + std::to_string(y[1]) + "]" : "[" + std::to_string(y[0]) + ",*]");
      y[size_t(axis)] += in[i][size_t(axis)];
    }
    return std::vector<Shape>{y};
  };
  // Rows joined are back to back; columns only when every part is one row.
  d.joins = [](const std::vector<Shape>& in, const Attrs& at) {
    const int64_t axis = at.i("axis");
    std::vector<int64_t> at_element;
    int64_t off = 0;
    for (const Shape& s : in) {
      at_element.push_back(axis == 0 || s.empty() || s[0] == 1 ? off : -1);
      if (!s.empty()) off += numel(s);
    }
    return at_element;
  };
  d.cpu = [](CpuArgs& a) {
    const int64_t axis = a.attrs.i("axis");
    int64_t off = 0;
    for (const HostTensor* t : a.in) {
      if (!t) continue;
      copy_cpu(concat_copy(t->shape, axis, off, a.out[0]->shape), t->f32(), a.out[0]->f32());
      off += t->shape[size_t(axis)];
    }
  };
  d.vulkan = [](VulkanArgs& a) {
    const int64_t axis = a.attrs.i("axis");
    int64_t off = 0;
    for (const DeviceTensor& t : a.in) {
      if (!t.present()) continue;
      copy_vulkan(a, concat_copy(t.shape, axis, off, a.out[0].shape), t, a.out[0]);
      off += t.shape[size_t(axis)];
    }
  };
  return d;
}

// ---- reshape

OpDef make_reshape() {
  OpDef d;
  d.name = "reshape";
  d.summary = "the same elements in another shape (a copy)";
  d.inputs = {{"x", "any"}};
  d.attrs = {{"shape", "", "comma-separated sizes with the same product"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs& at) {
    Shape y = parse_shape(at.str("shape"));
    if (numel(y) != numel(in[0]))
      shape_error(*find_op("reshape"), 0, in[0], "as many elements as " + shape_str(y));
    return std::vector<Shape>{y};
  };
  d.cpu = [](CpuArgs& a) { std::memcpy(a.out[0]->f32(), a.in[0]->f32(), a.in[0]->nbytes()); };
  d.vulkan = [](VulkanArgs& a) {
    const int64_t n = a.in[0].numel();
    // As rows of 4096 so that the grid stays within the device's limits.
    const int64_t cols = std::min<int64_t>(n, 4096);
    const int64_t full = cols ? n / cols : 0, rest = n - full * cols;
    copy_vulkan(a, {full, cols, 0, cols, 1, 0, cols}, a.in[0], a.out[0]);
    copy_vulkan(a, {rest ? 1 : 0, rest, full * cols, 0, 1, full * cols, 0}, a.in[0], a.out[0]);
  };
  d.view = [](const std::vector<Shape>&, const Attrs&) -> int64_t { return 0; };
  return d;
}

}  // namespace

SCALEHP_REGISTER_OP(transpose, make_transpose());
SCALEHP_REGISTER_OP(slice, make_slice());
SCALEHP_REGISTER_OP(concat, make_concat());
SCALEHP_REGISTER_OP(reshape, make_reshape());

}  // namespace scalehp
