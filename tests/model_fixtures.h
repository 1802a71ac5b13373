#pragma once
// Model files with one weight tensor rewritten, for the tests of what the
// engine and the CLI make of a model whose arithmetic overflows.
#include <gtest/gtest.h>

#include <cstdint>
#include <cstring>
#include <functional>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "file_bytes.h"

namespace scalehp::testing {

// Model-file bytes with F32 tensor `tensor`'s element i set to value(i).
inline std::vector<uint8_t> model_with_tensor(std::vector<uint8_t> bytes, const std::string& tensor,
                                              const std::function<float(size_t)>& value) {
  uint64_t n = 0;
  for (int i = 0; i < 8; ++i) n |= uint64_t(bytes[size_t(i)]) << (8 * i);
  const nlohmann::json header = nlohmann::json::parse(bytes.begin() + 8, bytes.begin() + 8 + long(n));
  const nlohmann::json& e = header.at(tensor);
  EXPECT_EQ(e.at("dtype"), "F32") << tensor;
  const size_t begin = 8 + n + e.at("data_offsets")[0].get<size_t>();
  const size_t end = 8 + n + e.at("data_offsets")[1].get<size_t>();
  for (size_t i = 0; begin + 4 * i < end; ++i) {
    const float v = value(i);
    std::memcpy(bytes.data() + begin + 4 * i, &v, 4);
  }
  return bytes;
}

// The same for the model file at `path`.
inline std::vector<uint8_t> model_with_tensor(const std::string& path, const std::string& tensor,
                                              const std::function<float(size_t)>& value) {
  return model_with_tensor(read_file_bytes(path, "model file"), tensor, value);
}

// Finite weights whose sums overflow float32: the first input projection at
// ±3e38, alternating, so that every output is inf - inf = NaN.
inline std::vector<uint8_t> model_that_overflows(const std::string& path) {
  return model_with_tensor(path, "input_proj.0.0.weight", [](size_t i) { return i % 2 ? -3e38f : 3e38f; });
}

}  // namespace scalehp::testing
