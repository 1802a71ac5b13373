#pragma once
// A small .npy reader and writer (NumPy format 1.0/2.0/3.0, C order,
// little-endian): float32, int32, and int64 (read as int32, range-checked).
// Bad files are InputErrors that name the file and what is wrong.
#include <string>

#include "tensor.h"

namespace scalehp {

// `what` names the input in messages ("input x").
HostTensor read_npy(const std::string& path, const std::string& what = "");
void write_npy(const std::string& path, const HostTensor& t);

}  // namespace scalehp
