#pragma once
// Reading a whole file that a user named. `what` says what it is in the error
// ("image file", "model file"): "PATH: cannot open the model file".
#include <cstdint>
#include <string>
#include <vector>

namespace scalehp {

// Throws InputError when the file cannot be opened or read.
std::vector<uint8_t> read_file_bytes(const std::string& path, const std::string& what);

}  // namespace scalehp
