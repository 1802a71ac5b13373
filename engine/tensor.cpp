#include "tensor.h"

#if defined(__linux__)
#include <sys/mman.h>
#endif

#include <cstring>
#include <limits>

#include "error.h"

namespace scalehp {

namespace {
constexpr size_t kHugePage = size_t(2) << 20, kHugeFrom = size_t(4) << 20;
}

void* alloc_tensor_bytes(size_t bytes) {
  if (bytes < kHugeFrom) return ::operator new(bytes, std::align_val_t(kTensorAlignment));
  const size_t rounded = (bytes + kHugePage - 1) / kHugePage * kHugePage;
  void* p = ::operator new(rounded, std::align_val_t(kHugePage));
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  madvise(p, rounded, MADV_HUGEPAGE);  // a hint: where THP is off, nothing changes
#endif
  return p;
}

void free_tensor_bytes(void* p, size_t bytes) {
  ::operator delete(p, std::align_val_t(bytes < kHugeFrom ? kTensorAlignment : kHugePage));
}

const char* dtype_name(DType t) { return t == DType::F32 ? "float32" : "int32"; }

int64_t numel(const Shape& s) {
  int64_t n = 1;
  for (int64_t d : s)
    if (__builtin_mul_overflow(n, d, &n))
      throw Error("shape " + shape_str(s) + " has more elements than a 64-bit count holds");
  return n;
}

std::string shape_str(const Shape& s) {
  std::string r = "[";
  for (size_t i = 0; i < s.size(); ++i) r += (i ? "," : "") + std::to_string(s[i]);
  return r + "]";
}

HostTensor::HostTensor(Shape s, DType t, Uninitialized) : shape(std::move(s)), dtype(t) {
  for (int64_t d : shape)
    if (d < 0) throw Error("negative dimension in shape " + shape_str(shape));
  const int64_t n = scalehp::numel(shape);
  if (uint64_t(n) > std::numeric_limits<size_t>::max() / dtype_size(t))
    throw Error("shape " + shape_str(shape) + " has more bytes than memory can be addressed");
  bytes.resize(size_t(n) * dtype_size(t));
}

HostTensor::HostTensor(Shape s, DType t) : HostTensor(std::move(s), t, Uninitialized{}) {
  if (!bytes.empty()) std::memset(bytes.data(), 0, bytes.size());
}

void HostTensor::fill(float v) {
  int64_t n = numel();
  if (dtype == DType::F32)
    for (int64_t i = 0; i < n; ++i) f32()[i] = v;
  else
    for (int64_t i = 0; i < n; ++i) i32()[i] = int32_t(v);
}

}  // namespace scalehp
