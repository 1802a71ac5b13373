#pragma once
// A small .npy reader and writer (NumPy format 1.0/2.0/3.0, C order,
// little-endian): float32, int32, and int64 (read as int32, range-checked).
// Bad files are InputErrors that name the file and what is wrong.
#include <string>

#include "tensor.h"

namespace scalehp {

// `what` names the input in messages ("input x"); `stored`, where given, is set to the file's
// own dtype ("float32", "int32" or "int64": an int64 file gives an int32 tensor).
HostTensor read_npy(const std::string& path, const std::string& what = "", std::string* stored = nullptr);
void write_npy(const std::string& path, const HostTensor& t);

}  // namespace scalehp
