#include "model_file.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <nlohmann/json.hpp>
#include <string_view>
#include <tuple>

#include "error.h"
#include "file_bytes.h"
#include "json_parse.h"

namespace scalehp {
namespace {

// A header larger than this is not a model file of ours (the gdino-swint header
// is about 100 KiB); refusing it early keeps a corrupt length from allocating.
constexpr uint64_t kMaxHeaderBytes = 64ull << 20;

[[noreturn]] void fail(const std::string& label, const std::string& what) {
  throw InputError(label + ": " + what);
}

StoredDType parse_dtype(const std::string& label, const std::string& name, const std::string& s) {
  if (s == "F32") return StoredDType::F32;
  if (s == "F16") return StoredDType::F16;
  if (s == "BF16") return StoredDType::BF16;
  if (s == "I32") return StoredDType::I32;
  if (s == "I64") return StoredDType::I64;
  if (s == "BOOL") return StoredDType::BOOL;
  fail(label, "tensor " + name + " has dtype " + s + ", expected one of F32, F16, BF16, I32, I64, BOOL");
}

uint64_t read_u64le(const uint8_t* p) {
  uint64_t v = 0;
  for (int i = 7; i >= 0; --i) v = (v << 8) | p[i];
  return v;
}

}  // namespace

const char* stored_dtype_name(StoredDType dtype) {
  switch (dtype) {
    case StoredDType::F32: return "F32";
    case StoredDType::F16: return "F16";
    case StoredDType::BF16: return "BF16";
    case StoredDType::I32: return "I32";
    case StoredDType::I64: return "I64";
    case StoredDType::BOOL: return "BOOL";
  }
  return "?";
}

size_t stored_dtype_size(StoredDType dtype) {
  switch (dtype) {
    case StoredDType::F16:
    case StoredDType::BF16: return 2;
    case StoredDType::F32:
    case StoredDType::I32: return 4;
    case StoredDType::I64: return 8;
    case StoredDType::BOOL: return 1;
  }
  return 0;
}

int64_t TensorInfo::numel() const {
  int64_t n = 1;
  for (int64_t d : shape) n *= d;
  return n;
}

std::string shape_string(const std::vector<int64_t>& shape) {
  std::string s = "[";
  for (size_t i = 0; i < shape.size(); ++i) s += (i ? "," : "") + std::to_string(shape[i]);
  return s + "]";
}

float half_to_float(uint16_t h) {
  const uint32_t sign = uint32_t(h >> 15) << 31;
  const uint32_t exp = (h >> 10) & 0x1f;
  const uint32_t mant = h & 0x3ff;
  float f;
  if (exp == 0) {
    f = std::ldexp(float(mant), -24);  // zero and subnormals
    return sign ? -f : f;
  }
  uint32_t bits = exp == 31 ? (sign | 0x7f800000u | (mant << 13))
                            : (sign | ((exp + 112) << 23) | (mant << 13));
  std::memcpy(&f, &bits, 4);
  return f;
}

float bf16_to_float(uint16_t b) {
  uint32_t bits = uint32_t(b) << 16;
  float f;
  std::memcpy(&f, &bits, 4);
  return f;
}

std::string model_json_error(const std::exception& e, const char* text, size_t size) {
  if (const auto* p = dynamic_cast<const nlohmann::json::parse_error*>(&e);
      p && p->byte >= 1 && p->byte <= size) {
    const std::string_view rest(text + p->byte - 1, size - (p->byte - 1));  // from the last character read
    for (const char* constant : {"NaN", "Infinity"})
      if (rest.substr(0, std::strlen(constant)) == constant) {
        const bool minus = constant[0] == 'I' && p->byte >= 2 && text[p->byte - 2] == '-';
        return std::string(minus ? "-" : "") + constant + " is not JSON";
      }
  }
  std::string what = printable(e.what());
  if (what.size() > 240) what = what.substr(0, 240) + "...";
  return what;
}

ModelFile ModelFile::open(const std::string& path) { return parse(map_file_bytes(path, "model file"), path); }

ModelFile ModelFile::parse(std::vector<uint8_t> bytes, const std::string& label) {
  return parse(view_of_bytes(std::move(bytes)), label);
}

ModelFile ModelFile::parse(FileView view, const std::string& label) {
  ModelFile m;
  m.label_ = label;
  const uint8_t* bytes = view.data.get();
  const size_t size = view.size;
  if (size < 8)
    fail(label, "not a model file: " + std::to_string(size) +
                    " bytes, shorter than the 8-byte header length (truncated or empty?)");
  // A zip archive: what torch.save writes, so most likely a training checkpoint given for
  // the model file it is exported to.
  if (std::memcmp(bytes, "PK\x03\x04", 4) == 0)
    fail(label,
         "a zip archive (a training checkpoint such as ref.py train's last.pt?), not a model file: "
         "`ref.py export --checkpoint FILE --out MODEL.safetensors` makes one from a checkpoint");
  const uint64_t header_len = read_u64le(bytes);
  if (header_len < 2 || header_len > kMaxHeaderBytes || header_len > size - 8)
    fail(label, "corrupt or truncated model file: header length " + std::to_string(header_len) +
                    " does not fit a file of " + std::to_string(size) + " bytes");
  const char* header_begin = reinterpret_cast<const char*>(bytes + 8);
  // The parser stops at a NUL byte and would take what comes before it for the header.
  if (const void* nul = std::memchr(header_begin, 0, header_len))
    fail(label, "corrupt model file: the header holds a NUL byte at offset " +
                    std::to_string(static_cast<const char*>(nul) - header_begin + 8) +
                    " (it is JSON, padded with spaces)");
  // nlohmann's parser skips a byte-order mark, Python's json refuses one: neither writer puts it.
  if (header_len >= 3 && std::memcmp(header_begin, "\xef\xbb\xbf", 3) == 0)
    fail(label, "corrupt model file: the header is not valid JSON (it begins with a UTF-8 byte-order mark)");
  nlohmann::json header;
  try {
    header = parse_json(header_begin, header_begin + header_len);
  } catch (const InputError& e) {  // a tensor listed twice
    fail(label, std::string("corrupt model file: the header's ") + e.what());
  } catch (const nlohmann::json::exception& e) {
    fail(label, "corrupt model file: the header is not valid JSON (" +
                    model_json_error(e, header_begin, header_len) + ")");
  }
  if (!header.is_object()) fail(label, "corrupt model file: the header is not a JSON object");
  m.data_start_ = 8 + header_len;
  const size_t data_size = size - m.data_start_;

  for (auto it = header.begin(); it != header.end(); ++it) {
    const std::string& name = it.key();
    const nlohmann::json& entry = it.value();
    if (name == "__metadata__") {
      if (!entry.is_object()) fail(label, "__metadata__ is not a JSON object");
      for (auto kv = entry.begin(); kv != entry.end(); ++kv) {
        if (!kv.value().is_string()) fail(label, "metadata " + kv.key() + " is not a string");
        m.metadata_[kv.key()] = kv.value().get<std::string>();
      }
      continue;
    }
    if (!entry.is_object() || !entry.contains("dtype") || !entry.contains("shape") ||
        !entry.contains("data_offsets") || !entry["dtype"].is_string() || !entry["shape"].is_array() ||
        !entry["data_offsets"].is_array() || entry["data_offsets"].size() != 2)
      fail(label, "tensor " + name + ": header entry needs dtype, shape and data_offsets [begin, end]");
    TensorInfo t;
    t.name = name;
    t.dtype = parse_dtype(label, name, entry["dtype"].get<std::string>());
    uint64_t numel = 1;
    for (const auto& d : entry["shape"]) {
      if (!d.is_number_unsigned()) fail(label, "tensor " + name + ": shape holds a non-integer or negative size");
      const uint64_t v = d.get<uint64_t>();
      if (v != 0 && numel > (uint64_t(1) << 40) / v) fail(label, "tensor " + name + ": shape is absurdly large");
      numel *= v;
      t.shape.push_back(static_cast<int64_t>(v));
    }
    for (const auto& o : entry["data_offsets"])
      if (!o.is_number_unsigned()) fail(label, "tensor " + name + ": data_offsets are not non-negative integers");
    const uint64_t begin = entry["data_offsets"][0].get<uint64_t>();
    const uint64_t end = entry["data_offsets"][1].get<uint64_t>();
    if (begin > end || end > data_size)
      fail(label, "tensor " + name + ": data_offsets [" + std::to_string(begin) + ", " + std::to_string(end) +
                      "] lie outside the " + std::to_string(data_size) + "-byte data section (truncated file?)");
    if (end - begin != numel * stored_dtype_size(t.dtype))
      fail(label, "tensor " + name + ": " + std::to_string(end - begin) + " bytes for shape " +
                      shape_string(t.shape) + " of " + stored_dtype_name(t.dtype) + ", expected " +
                      std::to_string(numel * stored_dtype_size(t.dtype)));
    t.begin = begin;
    t.end = end;
    m.tensors_.emplace(name, std::move(t));
  }

  // The data section is the tensors' bytes end to end: no two overlap (two names aliasing the
  // same bytes is a corrupt file), and no byte is outside every tensor (a file that goes on
  // after its tensors was taken whole, however large).
  std::vector<const TensorInfo*> by_offset;
  for (const auto& kv : m.tensors_) by_offset.push_back(&kv.second);
  std::sort(by_offset.begin(), by_offset.end(), [](const TensorInfo* a, const TensorInfo* b) {
    return std::tie(a->begin, a->end, a->name) < std::tie(b->begin, b->end, b->name);
  });
  uint64_t covered = 0;
  for (size_t i = 0; i < by_offset.size(); ++i) {
    const TensorInfo* t = by_offset[i];
    if (t->begin < covered) fail(label, "tensors " + by_offset[i - 1]->name + " and " + t->name + " overlap");
    if (t->begin > covered)
      fail(label, "corrupt model file: bytes " + std::to_string(covered) + " to " + std::to_string(t->begin) +
                      " of the data section, before tensor " + t->name + ", belong to no tensor");
    covered = t->end;
  }
  if (covered != data_size)
    fail(label, "corrupt model file: " + std::to_string(data_size - covered) +
                    " bytes after the last tensor's data (" + std::to_string(covered) + " of the " +
                    std::to_string(data_size) + "-byte data section) belong to no tensor");
  m.bytes_ = std::move(view);
  return m;
}

const std::string& ModelFile::metadata(const std::string& key) const {
  auto it = metadata_.find(key);
  if (it == metadata_.end()) fail(label_, "metadata " + key + " is missing");
  return it->second;
}

std::vector<std::string> ModelFile::names() const {
  std::vector<std::string> out;
  for (const auto& kv : tensors_) out.push_back(kv.first);
  return out;
}

const TensorInfo& ModelFile::info(const std::string& name) const {
  auto it = tensors_.find(name);
  if (it == tensors_.end()) fail(label_, "tensor " + name + " is missing");
  return it->second;
}

void ModelFile::expect_shape(const TensorInfo& t, const std::vector<int64_t>& shape) const {
  if (t.shape != shape)
    fail(label_, "tensor " + t.name + " has shape " + shape_string(t.shape) + ", expected " + shape_string(shape));
}

void ModelFile::expect_dtype(const TensorInfo& t, std::initializer_list<StoredDType> kinds,
                             const char* expected) const {
  if (std::find(kinds.begin(), kinds.end(), t.dtype) == kinds.end())
    fail(label_, "tensor " + t.name + " has dtype " + stored_dtype_name(t.dtype) + ", expected " + expected);
}

void ModelFile::floats_into(const std::string& name, const std::vector<int64_t>& shape, float* out) const {
  const TensorInfo& t = info(name);
  expect_shape(t, shape);
  expect_dtype(t, {StoredDType::F32, StoredDType::F16, StoredDType::BF16}, "a float type");
  const size_t n = static_cast<size_t>(t.numel());
  const uint8_t* p = data(t);
  // Blocks of 4096 values, each checked while it is in cache (not a second
  // pass over the whole tensor).
  constexpr size_t kBlock = 4096;
  for (size_t b0 = 0; b0 < n; b0 += kBlock) {
    const size_t m = std::min(kBlock, n - b0);
    float* dst = out + b0;
    if (t.dtype == StoredDType::F32) {
      std::memcpy(dst, p + 4 * b0, m * 4);
    } else {
      for (size_t i = 0; i < m; ++i) {
        const size_t k = b0 + i;
        const uint16_t v = uint16_t(p[2 * k] | (p[2 * k + 1] << 8));
        dst[i] = t.dtype == StoredDType::F16 ? half_to_float(v) : bf16_to_float(v);
      }
    }
    for (size_t i = 0; i < m; ++i)
      if (!std::isfinite(dst[i]))
        fail(label_, "tensor " + name + " holds a non-finite value at flat index " + std::to_string(b0 + i));
  }
}

std::vector<float> ModelFile::floats(const std::string& name, const std::vector<int64_t>& shape) const {
  std::vector<float> out(static_cast<size_t>(info(name).numel()));
  floats_into(name, shape, out.data());
  return out;
}

std::vector<int64_t> ModelFile::ints(const std::string& name, const std::vector<int64_t>& shape) const {
  const TensorInfo& t = info(name);
  expect_shape(t, shape);
  expect_dtype(t, {StoredDType::I64, StoredDType::I32}, "I64 or I32");
  const size_t n = static_cast<size_t>(t.numel());
  std::vector<int64_t> out(n);
  const uint8_t* p = data(t);
  if (t.dtype == StoredDType::I64) {
    std::memcpy(out.data(), p, n * 8);
  } else {
    for (size_t i = 0; i < n; ++i) {
      int32_t v;
      std::memcpy(&v, p + 4 * i, 4);
      out[i] = v;
    }
  }
  return out;
}

std::vector<int64_t> ModelFile::bools(const std::string& name, const std::vector<int64_t>& shape) const {
  const TensorInfo& t = info(name);
  expect_shape(t, shape);
  expect_dtype(t, {StoredDType::BOOL}, "BOOL");
  const size_t n = static_cast<size_t>(t.numel());
  std::vector<int64_t> out(n);
  const uint8_t* p = data(t);
  for (size_t i = 0; i < n; ++i) {
    if (p[i] > 1)
      fail(label_,
           "tensor " + name + " holds a BOOL byte other than 0 or 1 at flat index " + std::to_string(i));
    out[i] = p[i];
  }
  return out;
}

}  // namespace scalehp
