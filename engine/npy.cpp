#include "npy.h"

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <vector>

#include "error.h"
#include "file_bytes.h"

namespace scalehp {

namespace {

// The header's dictionary, a Python literal as NumPy writes it:
//   {'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }
// then spaces and a newline. Its three keys each once and no other, as NumPy's reader asks:
// a header with no closing brace, an extra key, 'shape': (12) (an int, not a tuple) or a key
// given twice (NumPy takes the last) was read.
struct NpyHeader {
  std::string descr, order;  // order as written: True, False or what else the file holds
  Shape shape;
};

NpyHeader parse_header(const std::string& h, const std::string& where) {
  const std::string malformed = where + ": malformed .npy header";
  size_t i = 0;
  auto skip = [&] {
    while (i < h.size() && (h[i] == ' ' || h[i] == '\t' || h[i] == '\n' || h[i] == '\r')) ++i;
  };
  auto quoted = [&]() -> std::string {
    if (i >= h.size() || (h[i] != '\'' && h[i] != '"')) throw InputError(malformed);
    const size_t e = h.find(h[i], i + 1);
    if (e == std::string::npos) throw InputError(malformed);
    std::string v = h.substr(i + 1, e - i - 1);
    i = e + 1;
    return v;
  };
  auto shape = [&]() -> Shape {
    const size_t b = i;
    if (i >= h.size() || h[i] != '(') throw InputError(where + ": malformed shape in .npy header");
    const size_t e = h.find(')', i);
    if (e == std::string::npos) throw InputError(where + ": malformed shape in .npy header");
    const std::string text = h.substr(b, e - b + 1);
    Shape out;
    size_t commas = 0;
    for (i = b + 1; i < e;) {
      skip();
      if (i >= e) break;
      size_t used = 0;
      long long d = -1;
      if (h[i] >= '0' && h[i] <= '9') {
        try {
          d = std::stoll(h.substr(i, e - i), &used);
        } catch (...) {
          used = 0;
        }
      }
      if (!used) throw InputError(where + ": bad shape " + text + " in .npy header");
      out.push_back(d);
      i += used;
      skip();
      if (i < e && h[i] != ',') throw InputError(where + ": bad shape " + text + " in .npy header");
      if (i < e) ++i, ++commas;
    }
    if (out.size() == 1 && commas == 0)  // (12) is the number 12
      throw InputError(where + ": bad shape " + text + " in .npy header (a tuple of one size is (12,))");
    i = e + 1;
    return out;
  };
  NpyHeader r;
  bool seen_descr = false, seen_order = false, seen_shape = false;
  skip();
  if (i >= h.size() || h[i] != '{') throw InputError(malformed);
  ++i;
  for (;;) {
    skip();
    if (i < h.size() && h[i] == '}') break;
    const std::string key = quoted();
    skip();
    if (i >= h.size() || h[i] != ':') throw InputError(malformed);
    ++i;
    skip();
    bool* seen = key == "descr"           ? &seen_descr
                 : key == "fortran_order" ? &seen_order
                 : key == "shape"         ? &seen_shape
                                          : nullptr;
    if (!seen) throw InputError(where + ": .npy header has a key '" + key + "' NumPy does not write");
    if (*seen) throw InputError(where + ": .npy header gives '" + key + "' twice");
    *seen = true;
    if (key == "descr") {
      r.descr = quoted();
    } else if (key == "shape") {
      r.shape = shape();
    } else {
      const size_t e = h.find_first_of(",}", i);
      if (e == std::string::npos) throw InputError(malformed);
      r.order = h.substr(i, e - i);
      while (!r.order.empty() && r.order.back() == ' ') r.order.pop_back();
      i = e;
    }
    skip();
    if (i < h.size() && h[i] == ',') {
      ++i;
      continue;
    }
    if (i < h.size() && h[i] == '}') break;
    throw InputError(malformed);
  }
  ++i;
  skip();
  if (i != h.size()) throw InputError(malformed + " (text after its closing brace)");
  for (const auto& [seen, key] :
       {std::pair{seen_descr, "descr"}, {seen_order, "fortran_order"}, {seen_shape, "shape"}})
    if (!seen) throw InputError(where + ": .npy header has no '" + key + "'");
  return r;
}

}  // namespace

HostTensor read_npy(const std::string& path, const std::string& what, std::string* stored) {
  const std::string where = what.empty() ? path : what + " (" + path + ")";
  // A directory opens on Linux and read as "bad magic".
  std::error_code ec;
  if (std::filesystem::is_directory(path, ec)) throw InputError(where + ": is a directory, not a .npy file");
  errno = 0;
  std::ifstream f(path, std::ios::binary);
  if (const int err = errno; !f) throw InputError(where + ": cannot open the file" + system_reason(err));
  char magic[8];
  if (!f.read(magic, 8) || std::memcmp(magic, "\x93NUMPY", 6) != 0)
    throw InputError(where + ": not a .npy file (bad magic)");
  const int major = static_cast<unsigned char>(magic[6]);
  uint32_t hlen = 0;
  if (major == 1) {
    unsigned char b[2];
    if (!f.read(reinterpret_cast<char*>(b), 2)) throw InputError(where + ": truncated .npy header");
    hlen = b[0] | (b[1] << 8);
  } else if (major == 2 || major == 3) {
    unsigned char b[4];
    if (!f.read(reinterpret_cast<char*>(b), 4)) throw InputError(where + ": truncated .npy header");
    hlen = b[0] | (b[1] << 8) | (b[2] << 16) | (uint32_t(b[3]) << 24);
  } else {
    throw InputError(where + ": unsupported .npy version " + std::to_string(major));
  }
  if (hlen > (1u << 20)) throw InputError(where + ": .npy header is implausibly long");
  std::string header(hlen, '\0');
  if (!f.read(header.data(), hlen)) throw InputError(where + ": truncated .npy header");
  const NpyHeader parsed = parse_header(header, where);
  const std::string& descr = parsed.descr;
  const std::string& order = parsed.order;
  const Shape& shape = parsed.shape;
  if (order == "True")
    throw InputError(where + ": Fortran-order arrays are not supported (save with np.ascontiguousarray)");
  if (order != "False")
    throw InputError(where + ": .npy header's fortran_order is '" + order + "', expected True or False");
  // NumPy's own limit: an array of more could be read, and its output not loaded by NumPy.
  if (shape.size() > 32)
    throw InputError(where + ": has " + std::to_string(shape.size()) + " dimensions, more than NumPy's 32");
  int64_t n = 1;
  for (int64_t d : shape) {
    if (d > 0 && n > std::numeric_limits<int32_t>::max() / d)
      throw InputError(where + ": array is too large");
    n *= d;
  }
  int elem = 0;
  DType dtype = DType::F32;
  if (descr == "<f4" || descr == "=f4") {
    elem = 4;
    if (stored) *stored = "float32";
  } else if (descr == "<i4" || descr == "=i4") {
    elem = 4, dtype = DType::I32;
    if (stored) *stored = "int32";
  } else if (descr == "<i8" || descr == "=i8") {
    elem = 8, dtype = DType::I32;
    if (stored) *stored = "int64";
  } else {
    throw InputError(where + ": dtype '" + descr +
                     "' is not supported; expected float32 (<f4) or int32/int64");
  }
  // The file's length before its data: a header that claims 2e9 elements is
  // refused on the spot, not after 8 GB were allocated (a pipe cannot seek:
  // its read below says it).
  const std::streamoff start = f.tellg();
  if (start >= 0 && f.seekg(0, std::ios::end)) {
    const std::streamoff end = f.tellg();
    if (end >= start && uint64_t(end - start) < uint64_t(n) * uint64_t(elem))
      throw InputError(where + ": file is shorter than its shape " + shape_str(shape) + " needs");
    f.seekg(start);
  }
  f.clear();
  std::vector<uint8_t> raw(size_t(n) * elem);
  if (!f.read(reinterpret_cast<char*>(raw.data()), std::streamsize(raw.size())))
    throw InputError(where + ": file is shorter than its shape " + shape_str(shape) + " needs");
  HostTensor t(shape, dtype);
  if (elem == 4) {
    if (!raw.empty()) std::memcpy(t.bytes.data(), raw.data(), raw.size());  // no null pointers to memcpy
  } else {
    for (int64_t i = 0; i < n; ++i) {
      int64_t v;
      std::memcpy(&v, raw.data() + 8 * i, 8);
      if (v < std::numeric_limits<int32_t>::min() || v > std::numeric_limits<int32_t>::max())
        throw InputError(where + ": int64 value " + std::to_string(v) + " does not fit in int32");
      t.i32()[i] = int32_t(v);
    }
  }
  return t;
}

void write_npy(const std::string& path, const HostTensor& t) {
  // A file read_npy would refuse ("shorter than its shape needs") is not written.
  if (uint64_t(t.numel()) * dtype_size(t.dtype) != t.bytes.size())
    throw Error(path + ": a tensor of shape " + shape_str(t.shape) + " needs " +
                std::to_string(uint64_t(t.numel()) * dtype_size(t.dtype)) + " bytes, and this one holds " +
                std::to_string(t.bytes.size()));
  std::string shape = "(";
  for (size_t i = 0; i < t.shape.size(); ++i)
    shape += std::to_string(t.shape[i]) + (t.shape.size() == 1 ? "," : i + 1 < t.shape.size() ? ", " : "");
  shape += ")";
  std::string header = std::string("{'descr': '") + (t.dtype == DType::F32 ? "<f4" : "<i4") +
                       "', 'fortran_order': False, 'shape': " + shape + ", }";
  // Pad so that the data starts at a multiple of 64 bytes; end with '\n'.
  size_t total = 10 + header.size() + 1;
  header.append((64 - total % 64) % 64, ' ');
  header += '\n';
  const uint16_t hlen = uint16_t(header.size());
  std::string bytes = std::string("\x93NUMPY\x01\x00", 8) + char(hlen & 0xff) + char(hlen >> 8) + header;
  bytes.append(reinterpret_cast<const char*>(t.bytes.data()), t.bytes.size());
  write_file_bytes(path, bytes.data(), bytes.size());
}

}  // namespace scalehp
