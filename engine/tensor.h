#pragma once
// Host-side tensors: a shape, a dtype and the bytes, row-major. Both backends
// and the .npy reader speak this type; the CPU references map it with Eigen.
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <new>
#include <string>
#include <utility>
#include <vector>

namespace scalehp {

enum class DType { F32, I32 };

const char* dtype_name(DType t);
inline size_t dtype_size(DType) { return 4; }

using Shape = std::vector<int64_t>;

// The product of the dimensions; Error where it overflows int64_t.
int64_t numel(const Shape& s);
// "[300,256]"
std::string shape_str(const Shape& s);

// Every tensor's storage starts on a 64-byte boundary (an AVX-512 vector, a
// cache line). Eigen's vectorized reductions peel the unaligned head of an
// array one scalar at a time, so their summation order, and with it the last
// bit of a mean or a norm, follows the address: with malloc's 16-byte
// alignment the CPU backend gave different results from run to run.
inline constexpr size_t kTensorAlignment = 64;

// Storage of `bytes` with kTensorAlignment. Blocks of 4 MiB and more are
// 2 MiB-aligned and, on Linux, marked for transparent huge pages before their
// first touch: a large tensor then faults in 2 MiB at a time instead of 4 KiB
// (on a VM each fault is dear: a ScaleHP model at 1280 px faults in over a
// GiB of activations on its first run). free_tensor_bytes takes the same size.
void* alloc_tensor_bytes(size_t bytes);
void free_tensor_bytes(void* p, size_t bytes);

template <class T>
struct TensorAllocator {
  using value_type = T;
  TensorAllocator() = default;
  template <class U>
  TensorAllocator(const TensorAllocator<U>&) {}
  T* allocate(size_t n) { return static_cast<T*>(alloc_tensor_bytes(n * sizeof(T))); }
  void deallocate(T* p, size_t n) { free_tensor_bytes(p, n * sizeof(T)); }
  // Default-initialized on resize (no zeroing): HostTensor zeroes explicitly
  // unless its storage is about to be overwritten whole (HostTensor::Uninitialized).
  template <class U>
  void construct(U* p) noexcept {
    ::new (static_cast<void*>(p)) U;
  }
  template <class U, class... A>
  void construct(U* p, A&&... a) {
    ::new (static_cast<void*>(p)) U(std::forward<A>(a)...);
  }
  friend bool operator==(const TensorAllocator&, const TensorAllocator&) { return true; }
  friend bool operator!=(const TensorAllocator&, const TensorAllocator&) { return false; }
};

using TensorBytes = std::vector<uint8_t, TensorAllocator<uint8_t>>;

struct HostTensor {
  Shape shape;
  DType dtype = DType::F32;
  TensorBytes bytes;

  HostTensor() = default;
  HostTensor(Shape s, DType t = DType::F32);  // zero-filled
  // Storage left as the allocator gives it, for a tensor the caller writes
  // whole at once (a weight read from the model file, a poisoned output):
  // one pass over fresh memory instead of two.
  struct Uninitialized {};
  HostTensor(Shape s, DType t, Uninitialized);

  int64_t numel() const { return scalehp::numel(shape); }
  size_t nbytes() const { return bytes.size(); }
  bool empty() const { return shape.empty() && bytes.empty(); }
  int64_t dim(int i) const { return shape[i < 0 ? shape.size() + i : i]; }
  int rank() const { return int(shape.size()); }

  float* f32() { return reinterpret_cast<float*>(bytes.data()); }
  const float* f32() const { return reinterpret_cast<const float*>(bytes.data()); }
  int32_t* i32() { return reinterpret_cast<int32_t*>(bytes.data()); }
  const int32_t* i32() const { return reinterpret_cast<const int32_t*>(bytes.data()); }

  // Fills every element with the same float (or int) value.
  void fill(float v);
};

}  // namespace scalehp
