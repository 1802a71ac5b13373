#pragma once
// Embedded SPIR-V of every shader in shaders/, generated at build time.
#include <cstddef>
#include <cstdint>

namespace scalehp {

struct SpirvBlob {
  const char* name;       // file stem of the shader, e.g. "linear"
  const uint32_t* words;  // SPIR-V words
  size_t count;           // number of words
};

// The shader compiled from shaders/<name>.comp, or nullptr.
const SpirvBlob* find_spirv(const char* name);
// All shaders; the array ends with an entry whose name is nullptr.
const SpirvBlob* all_spirv();

}  // namespace scalehp
