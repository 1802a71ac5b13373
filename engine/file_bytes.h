#pragma once
// Reading a whole file that a user named. `what` says what it is in the error
// ("image file", "model file"): "PATH: cannot open the model file". Writing one
// whole, so that no reader ever sees it half written.
#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

namespace scalehp {

// The most bytes read_file_bytes reads: 2 GiB.
constexpr uint64_t kMaxFileBytes = uint64_t(2) << 30;

// Throws InputError when the file cannot be opened or read, or holds more than
// kMaxFileBytes (a file is refused by its size before it is read). A stream
// that cannot seek (a pipe, /dev/stdin) is read to its end, up to that bound.
std::vector<uint8_t> read_file_bytes(const std::string& path, const std::string& what);

// A whole file's bytes, read-only, shared by whoever holds a copy.
struct FileView {
  std::shared_ptr<const uint8_t> data;
  size_t size = 0;
};

// The file mapped into memory (read-only, private, its pages read as they are
// touched) where the system allows, else read whole: a large model file is then neither
// zero-filled nor copied before use. The mapping lives as long as a copy of
// `data`; a file truncated while mapped is outside what is checked (replacing
// it with a new file, e.g. by a rename, is safe). Throws InputError as
// read_file_bytes.
FileView map_file_bytes(const std::string& path, const std::string& what);

// An in-memory buffer as a FileView (it is moved, not copied).
FileView view_of_bytes(std::vector<uint8_t> bytes);

// Writes `size` bytes to `path` through a file beside it that has no name until every byte
// is written (Linux's O_TMPFILE; elsewhere a named temporary), then takes `path`'s name: a
// run stopped midway, or a full disk, leaves the previous file (or none), never a truncated
// one, and a run killed midway leaves no temporary. Throws Error "cannot write PATH: reason"
// (the system's, e.g. "No space left on device"), with the temporary removed.
// A symbolic link is written through (the file it names is replaced); a path
// that is not a regular file (a pipe, /dev/stdout) is written as it is.
void write_file_bytes(const std::string& path, const void* data, size_t size);

// Writes all `size` bytes to the POSIX file descriptor `fd`, again after a signal interrupts
// a write; false with the reason in *err (ENOSPC where a write writes nothing).
bool write_to_fd(int fd, const void* data, size_t size, int* err);

}  // namespace scalehp
