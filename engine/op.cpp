#include "op.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <memory>

#include "error.h"
#include "number_text.h"
#include "vk_context.h"
#include "vk_memory.h"

namespace scalehp {

Attrs& Attrs::set(const std::string& key, const std::string& value) {
  kv_[key] = value;
  return *this;
}
Attrs& Attrs::set(const std::string& key, double value) { return set(key, format_shortest(value)); }
Attrs& Attrs::set(const std::string& key, int64_t value) { return set(key, std::to_string(value)); }

const std::string& Attrs::str(const std::string& key) const {
  auto it = kv_.find(key);
  if (it == kv_.end()) throw InputError("attribute '" + key + "' is not set");
  return it->second;
}

int64_t Attrs::i(const std::string& key) const {
  const std::string& s = str(key);
  size_t used = 0;
  int64_t v = 0;
  try {
    v = std::stoll(s, &used);
  } catch (...) {
    used = 0;
  }
  if (used == 0 || used != s.size()) throw InputError("attribute " + key + "=" + s + " is not an integer");
  // Kernels take sizes, strides and counts as int: 4294967297 would have run as 1.
  if (v < -int64_t(std::numeric_limits<int32_t>::max()) || v > std::numeric_limits<int32_t>::max())
    throw InputError("attribute " + key + "=" + s + " is out of range (an integer attribute is at most " +
                     std::to_string(std::numeric_limits<int32_t>::max()) + " in magnitude)");
  return v;
}

double Attrs::f(const std::string& key) const {
  // std::from_chars, not std::stod: strtod reads the C locale's decimal point,
  // so in an application that set a German or French locale (Qt does at
  // start) "0.25" read as 0 and no model could be built.
  const std::string& s = str(key);
  double v = 0;
  const auto [end, err] = std::from_chars(s.data(), s.data() + s.size(), v);
  if (!s.empty() && err == std::errc::result_out_of_range && end == s.data() + s.size())
    throw InputError("attribute " + key + "=" + s + " is out of the range of a double");
  if (s.empty() || err != std::errc() || end != s.data() + s.size())
    throw InputError("attribute " + key + "=" + s + " is not a number");
  return v;
}

float Attrs::f32(const std::string& key) const {
  const double v = f(key);
  if (!std::isfinite(v)) throw InputError("attribute " + key + "=" + str(key) + " is not a finite number");
  if (!std::isfinite(float(v)))
    throw InputError("attribute " + key + "=" + str(key) +
                     " is beyond the range of a float32 (the kernels' type)");
  return float(v);
}

float Attrs::positive_f32(const std::string& op, const std::string& key) const {
  const float v = f32(key);
  if (!(v > 0))
    throw InputError(op + ": " + key + " must be positive" + (f(key) > 0 ? " as a float32" : "") + ", got " +
                     str(key));
  return v;
}

std::string Attrs::to_string() const {
  std::string r;
  for (const auto& [k, v] : kv_) r += (r.empty() ? "" : " ") + k + "=" + v;
  return r;
}

static std::map<std::string, std::unique_ptr<OpDef>>& registry() {
  static std::map<std::string, std::unique_ptr<OpDef>> ops;
  return ops;
}

bool register_op(OpDef def) {
  std::string name = def.name;
  if (name.empty() || !def.infer || !def.cpu || !def.vulkan) {
    std::fprintf(stderr, "scalehp: op '%s' is registered without name, infer, cpu or vulkan\n", name.c_str());
    std::abort();  // a programming error at static-initialization time
  }
  if (registry().count(name)) {
    std::fprintf(stderr, "scalehp: op '%s' is registered twice\n", name.c_str());
    std::abort();
  }
  registry()[name] = std::make_unique<OpDef>(std::move(def));
  return true;
}

const OpDef* find_op(const std::string& name) {
  auto it = registry().find(name);
  return it == registry().end() ? nullptr : it->second.get();
}

const OpDef& get_op(const std::string& name) {
  if (const OpDef* d = find_op(name)) return *d;
  std::string known;
  for (const auto& [n, d] : registry()) known += (known.empty() ? "" : ", ") + n;
  throw InputError("unknown op '" + name + "' (known: " + known + ")");
}

std::vector<const OpDef*> all_ops() {
  std::vector<const OpDef*> r;
  for (const auto& [n, d] : registry()) r.push_back(d.get());
  return r;
}

std::vector<Shape> input_shapes(const CpuArgs& a) {
  std::vector<Shape> shapes;
  for (const HostTensor* t : a.in) shapes.push_back(t ? t->shape : Shape{});
  return shapes;
}

std::vector<Shape> input_shapes(const VulkanArgs& a) {
  std::vector<Shape> shapes;
  for (const DeviceTensor& t : a.in) shapes.push_back(t.present() ? t.shape : Shape{});
  return shapes;
}

std::vector<int64_t> parse_row_groups(const std::string& op, const std::string& text) {
  std::vector<int64_t> rows;
  size_t i = 0;
  while (i <= text.size()) {
    const size_t j = std::min(text.find(',', i), text.size());
    const std::string part = text.substr(i, j - i);
    char* end = nullptr;
    const long long v = std::strtoll(part.c_str(), &end, 10);
    if (part.empty() || *end != '\0' || v <= 0)
      throw InputError(op + ": rows=" + text + " must list positive row counts, e.g. rows=2,42,42");
    rows.push_back(v);
    i = j + 1;
  }
  if (rows.size() > 4) throw InputError(op + ": rows=" + text + " has more than 4 groups");
  return rows;
}

Attrs resolve_attrs(const OpDef& def, const Attrs& given) {
  Attrs r;
  for (const auto& [k, v] : given.all()) {
    bool known =
        std::any_of(def.attrs.begin(), def.attrs.end(), [&](const AttrSpec& a) { return a.name == k; });
    if (!known) {
      std::string names;
      for (const AttrSpec& a : def.attrs) names += (names.empty() ? "" : ", ") + a.name;
      throw InputError(def.name + ": unknown attribute '" + k +
                       "' (attributes: " + (names.empty() ? "none" : names) + ")");
    }
  }
  for (const AttrSpec& a : def.attrs) {
    if (given.has(a.name))
      r.set(a.name, given.str(a.name));
    else if (!a.default_value.empty())
      r.set(a.name, a.default_value);
    else
      throw InputError(def.name + ": attribute '" + a.name + "' is required (" + a.doc + ")");
  }
  return r;
}

void shape_error(const OpDef& def, size_t input, const Shape& got, const std::string& expected) {
  std::string in = input < def.inputs.size() ? def.inputs[input].name : std::to_string(input);
  throw InputError(def.name + ": input " + in + " has shape " + shape_str(got) + ", expected " + expected);
}

std::vector<Shape> infer_shapes(const OpDef& def, const std::vector<Shape>& in,
                                const std::vector<DType>& dtypes, const Attrs& attrs) {
  if (in.size() > def.inputs.size())
    throw InputError(def.name + ": " + std::to_string(in.size()) + " inputs given, the op takes " +
                     std::to_string(def.inputs.size()));
  std::vector<Shape> shapes = in;
  shapes.resize(def.inputs.size());
  for (size_t i = 0; i < in.size(); ++i) {
    const InputSpec& s = def.inputs[i];
    if (shapes[i].empty() && s.optional) continue;  // absent optional input
    if (i < dtypes.size() && dtypes[i] != s.dtype)
      throw InputError(def.name + ": input " + s.name + " is " + dtype_name(dtypes[i]) + ", expected " +
                       dtype_name(s.dtype));
  }
  for (size_t i = 0; i < def.inputs.size(); ++i)
    if (!def.inputs[i].optional && (i >= in.size()))
      throw InputError(def.name + ": input " + def.inputs[i].name + " [" + def.inputs[i].shape +
                       "] is missing");
  return def.infer(shapes, attrs);
}

std::vector<HostTensor> random_inputs(const OpDef& def, const std::vector<Shape>& shapes, const Attrs& attrs,
                                      std::mt19937& rng) {
  std::vector<HostTensor> in;
  for (size_t i = 0; i < shapes.size(); ++i) {
    DType t = i < def.inputs.size() ? def.inputs[i].dtype : DType::F32;
    HostTensor h(shapes[i], t);
    if (shapes[i].empty() && i < def.inputs.size() && def.inputs[i].optional) h = HostTensor();
    if (t == DType::F32) {
      std::uniform_real_distribution<float> u(-1.f, 1.f);
      for (int64_t k = 0; k < h.numel() && !h.bytes.empty(); ++k) h.f32()[k] = u(rng);
    } else {
      std::uniform_int_distribution<int> u(0, 9);
      for (int64_t k = 0; k < h.numel() && !h.bytes.empty(); ++k) h.i32()[k] = u(rng);
    }
    in.push_back(std::move(h));
  }
  if (def.randomize) def.randomize(in, resolve_attrs(def, attrs), rng);
  return in;
}

DeviceTensor row_slice(const DeviceTensor& t, int64_t r0, int64_t n) {
  int64_t row = t.shape.empty() ? 1 : numel(t.shape) / std::max<int64_t>(t.shape[0], 1);
  DeviceTensor s = t;
  s.shape[0] = n;
  uint64_t bytes_per_row = uint64_t(row) * dtype_size(t.dtype);
  s.range.offset = t.range.offset + uint64_t(r0) * bytes_per_row;
  s.range.size = uint64_t(n) * bytes_per_row;
  if (t.range.arena && s.range.offset % t.range.arena->context().alignment())
    throw Error("row slice at row " + std::to_string(r0) + " of a " + shape_str(t.shape) +
                " tensor is not aligned for binding");
  return s;
}

void check_loop_iterations(const Context& ctx, const std::string& op, double iterations,
                           const std::string& shape) {
  if (iterations <= kLlvmpipeLoopLimit || ctx.info().driver.find("llvmpipe") == std::string::npos) return;
  throw InputError(op + ": at " + shape + " one invocation of its Vulkan kernel would run up to " +
                   format_fixed(iterations, 0) +
                   " loop iterations, and llvmpipe stops every loop of an invocation after 65535, which "
                   "would leave the output wrong; run it on the CPU backend or another Vulkan device");
}

int64_t rows_per_binding(const Context& ctx, int64_t row_bytes, int64_t multiple) {
  int64_t rows = int64_t(ctx.info().max_storage_buffer_range / uint64_t(std::max<int64_t>(row_bytes, 1)));
  // Slices start at multiples of `multiple` rows; that keeps offsets aligned
  // when multiple * row_bytes is a multiple of the binding alignment.
  while (multiple > 1 && (multiple * row_bytes) % int64_t(ctx.alignment())) multiple *= 2;
  if (rows <= 0)
    throw Error("a single row of " + std::to_string(row_bytes) + " bytes exceeds maxStorageBufferRange");
  // Fewer than `multiple` rows fit: fine when the tensor needs one chunk;
  // otherwise row_slice refuses the misaligned second chunk.
  return rows >= multiple ? rows / multiple * multiple : rows;
}

}  // namespace scalehp
