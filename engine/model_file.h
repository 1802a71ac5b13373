#pragma once
// Reading a model file: the safetensors layout of SPEC §8 (8-byte little-endian
// header length, JSON header, raw little-endian data). The file is untrusted
// input: the header length, every entry's dtype, shape and data offsets are
// checked against the file before anything is used, and a tensor that is
// missing, has another shape, or holds a NaN or infinity is an InputError that
// names the file and the tensor.
#include <cstdint>
#include <exception>
#include <initializer_list>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "file_bytes.h"

namespace scalehp {

enum class StoredDType { F32, F16, BF16, I32, I64, BOOL };

const char* stored_dtype_name(StoredDType dtype);
size_t stored_dtype_size(StoredDType dtype);

struct TensorInfo {
  std::string name;
  StoredDType dtype = StoredDType::F32;
  std::vector<int64_t> shape;
  size_t begin = 0;  // byte offsets into the data section
  size_t end = 0;
  int64_t numel() const;
};

std::string shape_string(const std::vector<int64_t>& shape);  // "[256,2048]"

class ModelFile {
 public:
  // Maps (or reads) and checks a whole file. `label` names it in errors
  // (usually the path).
  static ModelFile open(const std::string& path);
  static ModelFile parse(std::vector<uint8_t> bytes, const std::string& label);
  static ModelFile parse(FileView bytes, const std::string& label);

  const std::string& label() const { return label_; }
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  // Metadata value, or an InputError naming the key when it is absent.
  const std::string& metadata(const std::string& key) const;

  bool has(const std::string& name) const { return tensors_.count(name) != 0; }
  std::vector<std::string> names() const;
  const TensorInfo& info(const std::string& name) const;

  // The tensor as float32 (F16 and BF16 are widened), checked to have exactly
  // `shape` and only finite values.
  std::vector<float> floats(const std::string& name, const std::vector<int64_t>& shape) const;
  // The same into `out`, which holds the shape's element count.
  void floats_into(const std::string& name, const std::vector<int64_t>& shape, float* out) const;
  // The tensor as int64 (I32 or I64), checked to have exactly `shape`.
  std::vector<int64_t> ints(const std::string& name, const std::vector<int64_t>& shape) const;
  // A BOOL tensor as int64 0/1, checked to have exactly `shape` and only bytes 0 and 1.
  std::vector<int64_t> bools(const std::string& name, const std::vector<int64_t>& shape) const;

 private:
  const uint8_t* data(const TensorInfo& t) const { return bytes_.data.get() + data_start_ + t.begin; }
  void expect_shape(const TensorInfo& t, const std::vector<int64_t>& shape) const;
  // The tensor's dtype is one of `kinds`; else "tensor NAME has dtype D, expected <expected>".
  void expect_dtype(const TensorInfo& t, std::initializer_list<StoredDType> kinds,
                    const char* expected) const;

  std::string label_;
  FileView bytes_;
  size_t data_start_ = 0;
  std::map<std::string, TensorInfo> tensors_;
  std::map<std::string, std::string> metadata_;
};

// What a failed parse of a model file's JSON (its header, or scalehp.config) says: "NaN is
// not JSON" where the parser stopped at NaN, Infinity or -Infinity (ref.py's words: Python's
// json reads them, and ref.py refuses them by name), else the parser's own message, printable
// and cut to 240 characters (it quotes what it last read, for a long string most of the text).
std::string model_json_error(const std::exception& e, const char* text, size_t size);

// IEEE half and bfloat16 to float.
float half_to_float(uint16_t h);
float bf16_to_float(uint16_t b);

}  // namespace scalehp
