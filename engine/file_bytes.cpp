#include "file_bytes.h"

#include <filesystem>
#include <fstream>

#include "error.h"

namespace scalehp {

std::vector<uint8_t> read_file_bytes(const std::string& path, const std::string& what) {
  std::error_code ec;
  if (std::filesystem::is_directory(path, ec))  // opens on Linux, and tellg() is then garbage
    throw InputError(path + ": is a directory, not a " + what);
  std::ifstream in(path, std::ios::binary | std::ios::ate);
  if (!in) throw InputError(path + ": cannot open the " + what);
  const std::streamoff size = in.tellg();
  if (size < 0) throw InputError(path + ": cannot read the " + what);
  std::vector<uint8_t> bytes(static_cast<size_t>(size));
  in.seekg(0);
  if (size > 0 && !in.read(reinterpret_cast<char*>(bytes.data()), size))
    throw InputError(path + ": cannot read the " + what);
  return bytes;
}

}  // namespace scalehp
