#include "tensor.h"

#include "error.h"

namespace scalehp {

const char* dtype_name(DType t) { return t == DType::F32 ? "float32" : "int32"; }

int64_t numel(const Shape& s) {
  int64_t n = 1;
  for (int64_t d : s) n *= d;
  return n;
}

std::string shape_str(const Shape& s) {
  std::string r = "[";
  for (size_t i = 0; i < s.size(); ++i) r += (i ? "," : "") + std::to_string(s[i]);
  return r + "]";
}

HostTensor::HostTensor(Shape s, DType t) : shape(std::move(s)), dtype(t) {
  for (int64_t d : shape)
    if (d < 0) throw Error("negative dimension in shape " + shape_str(shape));
  bytes.resize(size_t(scalehp::numel(shape)) * dtype_size(t));
}

void HostTensor::fill(float v) {
  int64_t n = numel();
  if (dtype == DType::F32)
    for (int64_t i = 0; i < n; ++i) f32()[i] = v;
  else
    for (int64_t i = 0; i < n; ++i) i32()[i] = int32_t(v);
}

}  // namespace scalehp
