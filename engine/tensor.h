#pragma once
// Host-side tensors: a shape, a dtype and the bytes, row-major. Both backends
// and the .npy reader speak this type; the CPU references map it with Eigen.
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

namespace scalehp {

enum class DType { F32, I32 };

const char* dtype_name(DType t);
inline size_t dtype_size(DType) { return 4; }

using Shape = std::vector<int64_t>;

int64_t numel(const Shape& s);
// "[300,256]"
std::string shape_str(const Shape& s);

struct HostTensor {
  Shape shape;
  DType dtype = DType::F32;
  std::vector<uint8_t> bytes;

  HostTensor() = default;
  HostTensor(Shape s, DType t = DType::F32);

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
