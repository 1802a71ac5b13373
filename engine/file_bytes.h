#pragma once
// Reading a whole file that a user named. `what` says what it is in the error
// ("image file", "model file"): "PATH: cannot open the model file".
#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

namespace scalehp {

// Throws InputError when the file cannot be opened or read.
std::vector<uint8_t> read_file_bytes(const std::string& path, const std::string& what);

// A whole file's bytes, read-only, shared by whoever holds a copy.
struct FileView {
  std::shared_ptr<const uint8_t> data;
  size_t size = 0;
};

// The file mapped into memory (read-only, private, populated at once) where
// the system allows, else read whole: a large model file is then neither
// zero-filled nor copied before use. The mapping lives as long as a copy of
// `data`; a file truncated while mapped is outside what is checked (replacing
// it with a new file, e.g. by a rename, is safe). Throws InputError as
// read_file_bytes.
FileView map_file_bytes(const std::string& path, const std::string& what);

// An in-memory buffer as a FileView (it is moved, not copied).
FileView view_of_bytes(std::vector<uint8_t> bytes);

}  // namespace scalehp
