#include "file_bytes.h"

#include <atomic>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>

#if defined(__unix__) || defined(__APPLE__)
#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>
#define SCALEHP_HAVE_MMAP 1
#define SCALEHP_POSIX 1
#endif

#include "error.h"

namespace scalehp {

namespace {

// A directory opens on Linux (and tellg() then is garbage): refused by name.
void refuse_directory(const std::string& path, const std::string& what) {
  std::error_code ec;
  if (std::filesystem::is_directory(path, ec))
    throw InputError(path + ": is a directory, not " + (what.find_first_of("aeiou") == 0 ? "an " : "a ") +
                     what);
}

// With the system's reason (errno of the failed open): "No such file or directory",
// "Permission denied".
[[noreturn]] void cannot_open(const std::string& path, const std::string& what) {
  const int err = errno;
  throw InputError(path + ": cannot open the " + what + system_reason(err));
}

}  // namespace

std::vector<uint8_t> read_file_bytes(const std::string& path, const std::string& what) {
  refuse_directory(path, what);
  errno = 0;
  std::ifstream in(path, std::ios::binary);
  if (!in) cannot_open(path, what);
  std::vector<uint8_t> bytes;
  const auto cannot_read = [&] {
    const int err = errno;
    return InputError(path + ": cannot read the " + what + system_reason(err));
  };
  in.seekg(0, std::ios::end);
  const std::streamoff size = in ? std::streamoff(in.tellg()) : -1;
  if (size >= 0) {
    // Refused by its size, before a byte is read: a 30 GB file named as an image was read
    // whole (and ran memory out) before the decoder could say it was none.
    if (uint64_t(size) > kMaxFileBytes)
      throw InputError(path + ": " + std::to_string(size) + " bytes, more than the 2 GiB read for the " +
                       what);
    bytes.resize(static_cast<size_t>(size));
    in.seekg(0);
    if (size > 0 && !in.read(reinterpret_cast<char*>(bytes.data()), size)) throw cannot_read();
    return bytes;
  }
  // Not seekable (a pipe: `cat hand.jpg | scalehp infer /dev/stdin`): read to its end, up to
  // the same bound, so that an endless stream is refused rather than read until memory runs
  // out. In chunks joined at the end, so that the bound is what it costs: one growing vector
  // doubled its capacity to 4 GiB on the way to 2.
  in.clear();
  errno = 0;
  constexpr size_t kChunk = size_t(1) << 20;
  std::vector<std::vector<uint8_t>> chunks;
  size_t total = 0;
  for (;;) {
    std::vector<uint8_t> chunk(kChunk);
    in.read(reinterpret_cast<char*>(chunk.data()), std::streamsize(kChunk));
    const size_t n = size_t(in.gcount());
    if (n == 0) break;
    total += n;
    if (total > kMaxFileBytes)
      throw InputError(path + ": more than 2 GiB read from a stream, too much for the " + what);
    chunk.resize(n);
    chunks.push_back(std::move(chunk));
    if (!in) break;
  }
  if (in.bad()) throw cannot_read();
  bytes.reserve(total);
  for (auto& c : chunks) {  // each freed once copied: a stream near the bound costs 2 GiB, not 4
    bytes.insert(bytes.end(), c.begin(), c.end());
    std::vector<uint8_t>().swap(c);
  }
  return bytes;
}

FileView view_of_bytes(std::vector<uint8_t> bytes) {
  auto holder = std::make_shared<std::vector<uint8_t>>(std::move(bytes));
  return {std::shared_ptr<const uint8_t>(holder, holder->data()), holder->size()};
}

FileView map_file_bytes(const std::string& path, const std::string& what) {
#ifdef SCALEHP_HAVE_MMAP
  refuse_directory(path, what);
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) cannot_open(path, what);
  struct stat st {};
  void* p = MAP_FAILED;
  if (::fstat(fd, &st) == 0 && S_ISREG(st.st_mode) && st.st_size > 0) {
    // Not MAP_POPULATE: that read the whole file before its header was checked (a model
    // file with 12 GB after its tensors took 21 s and 12 GB before it was refused).
    p = ::mmap(nullptr, size_t(st.st_size), PROT_READ, MAP_PRIVATE, fd, 0);
  }
  ::close(fd);  // the mapping keeps the file
  if (p != MAP_FAILED) {
    const size_t n = size_t(st.st_size);
    return {std::shared_ptr<const uint8_t>(static_cast<const uint8_t*>(p),
                                           [n](const uint8_t* q) { ::munmap(const_cast<uint8_t*>(q), n); }),
            n};
  }
#endif
  return view_of_bytes(read_file_bytes(path, what));  // empty, a pipe, or no mmap
}

namespace {

// Writes the bytes to `file` opened as given; false with errno on failure.
bool write_to(const std::string& file, const void* data, size_t size, int* err) {
  std::FILE* f = std::fopen(file.c_str(), "wb");
  if (!f) {
    *err = errno;
    return false;
  }
  bool ok = size == 0 || std::fwrite(data, 1, size, f) == size;
  *err = ok ? 0 : errno;
  if (std::fclose(f) != 0 && ok) {  // a full disk often shows only here
    ok = false;
    *err = errno;
  }
  if (!ok && !*err) *err = EIO;
  return ok;
}

}  // namespace

#ifdef SCALEHP_POSIX
bool write_to_fd(int fd, const void* data, size_t size, int* err) {
  for (size_t done = 0; done < size;) {
    const ssize_t n = ::write(fd, static_cast<const char*>(data) + done, size - done);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) {
      *err = n < 0 ? errno : ENOSPC;
      return false;
    }
    done += size_t(n);
  }
  return true;
}
#endif

void write_file_bytes(const std::string& path, const void* data, size_t size) {
  namespace fs = std::filesystem;
  int err = 0;
  std::error_code ec;
  // Something that is not a file (a pipe, /dev/stdout, a device) cannot be replaced by a rename,
  // and must not be: it is written as it is.
  const fs::file_status st = fs::status(path, ec);
  if (!ec && fs::exists(st) && !fs::is_regular_file(st)) {
    if (!write_to(path, data, size, &err)) throw Error("cannot write " + path + ": " + std::strerror(err));
    return;
  }
  // A link is written through, as opening it would: the file it names is replaced, not the link.
  std::string dest = path;
  if (fs::is_symlink(fs::symlink_status(path, ec))) {
    const fs::path real = fs::weakly_canonical(path, ec);
    if (!ec) dest = real.string();
  }
  // One name per process and write: engines in several threads may write at once.
  static std::atomic<unsigned> writes{0};
#ifdef SCALEHP_POSIX
  const long pid = long(::getpid());
#else
  const long pid = 0;
#endif
  const std::string tmp = dest + ".tmp-" + std::to_string(pid) + "-" + std::to_string(writes++);
#ifdef O_TMPFILE
  // The bytes go to a file without a name in the destination's directory, which is named
  // only once it is whole: a run killed mid-write (a big --out file, a full disk that is
  // slow to fail) leaves nothing behind, where a named temporary would stay.
  const std::string dir = fs::path(dest).has_parent_path() ? fs::path(dest).parent_path().string() : ".";
  const int fd = ::open(dir.c_str(), O_TMPFILE | O_WRONLY | O_CLOEXEC, 0666);  // umask applies
  if (fd >= 0) {
    const bool ok = write_to_fd(fd, data, size, &err);
    if (ok) {
      // Named through /proc (linkat's AT_EMPTY_PATH needs a capability): at once as the
      // destination when there is none, else as the temporary name, renamed over it.
      const std::string self = "/proc/self/fd/" + std::to_string(fd);
      const bool fresh = !fs::exists(fs::symlink_status(dest, ec));
      const std::string& name = fresh ? dest : tmp;
      if (::linkat(AT_FDCWD, self.c_str(), AT_FDCWD, name.c_str(), AT_SYMLINK_FOLLOW) == 0) {
        ::close(fd);
        if (fresh) return;
        if (std::rename(tmp.c_str(), dest.c_str()) == 0) return;
        err = errno;
        std::remove(tmp.c_str());
        throw Error("cannot write " + path + ": " + std::strerror(err));
      }
      // No /proc, or the destination appeared meanwhile: write it again the named way.
    }
    ::close(fd);
    if (!ok) throw Error("cannot write " + path + ": " + std::strerror(err));
  }
  // Otherwise the file system has no unnamed files (O_TMPFILE is Linux's, and not every file
  // system's): a named temporary, renamed over the destination.
#endif
  if (!write_to(tmp, data, size, &err) || (std::rename(tmp.c_str(), dest.c_str()) != 0 && (err = errno))) {
    std::remove(tmp.c_str());
    throw Error("cannot write " + path + ": " + std::strerror(err));
  }
}

}  // namespace scalehp
