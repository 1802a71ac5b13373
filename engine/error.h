#pragma once
// Errors a user can act on. Bad input (files, shapes, arguments) throws
// InputError, which the command-line tool turns into one line and exit code 2;
// anything else that goes wrong (a Vulkan failure, an internal invariant)
// throws Error and exits with 1.
#include <cerrno>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <stdexcept>
#include <string>

namespace scalehp {

struct Error : std::runtime_error {
  using std::runtime_error::runtime_error;
};

struct InputError : Error {
  using Error::Error;
};

// ": " and the system's reason for errno `err` ("No such file or directory"), to
// end a message with; "" when there is none (err 0). Take errno before the
// message is built: its other parts may allocate, which may change errno.
inline std::string system_reason(int err) {
  return err ? std::string(": ") + std::strerror(err) : std::string();
}

// `text` with every byte outside printable ASCII written as \xNN. For messages
// that quote a damaged file's bytes (a JSON parser's "last read: ..."), which
// would otherwise put invalid UTF-8 or control characters on the terminal.
inline std::string printable(const std::string& text) {
  std::string out;
  for (const unsigned char c : text) {
    if (c >= 0x20 && c < 0x7f) {
      out += char(c);
    } else {
      char hex[5];
      std::snprintf(hex, sizeof hex, "\\x%02x", c);
      out += hex;
    }
  }
  return out;
}

// `text` as a terminal may show it: valid UTF-8 is kept (a name in any script), but control
// characters (C0, DEL, C1) and bytes that are not UTF-8 are written as \xNN. For messages
// that name files: a name may hold a newline, which would split a message in two, or an
// escape sequence, which a terminal would obey. tools/python's files.terminal_text is its twin.
inline std::string terminal_text(const std::string& text) {
  std::string out;
  auto hex = [&](unsigned char c) {
    char h[5];
    std::snprintf(h, sizeof h, "\\x%02x", c);
    out += h;
  };
  for (size_t i = 0; i < text.size();) {
    const unsigned char c = static_cast<unsigned char>(text[i]);
    if (c < 0x80) {
      if (c < 0x20 || c == 0x7f)
        hex(c);
      else
        out += char(c);
      ++i;
      continue;
    }
    // A UTF-8 sequence: its length by its lead byte, then no overlong form, surrogate or
    // code point past U+10FFFF.
    const size_t n = c >= 0xc2 && c <= 0xdf ? 2 : c >= 0xe0 && c <= 0xef ? 3 : c >= 0xf0 && c <= 0xf4 ? 4 : 0;
    uint32_t cp = n == 2 ? c & 0x1fu : n == 3 ? c & 0x0fu : c & 0x07u;
    bool ok = n > 0 && i + n <= text.size();
    for (size_t k = 1; ok && k < n; ++k) {
      const unsigned char d = static_cast<unsigned char>(text[i + k]);
      ok = (d & 0xc0) == 0x80;
      cp = cp << 6 | (d & 0x3fu);
    }
    ok = ok && !(n == 3 && (cp < 0x800 || (cp >= 0xd800 && cp <= 0xdfff))) &&
         !(n == 4 && (cp < 0x10000 || cp > 0x10ffff));
    if (!ok) {
      hex(c);
      ++i;
      continue;
    }
    if (cp <= 0x9f)  // C1 controls, U+0080-U+009F
      for (size_t k = 0; k < n; ++k) hex(static_cast<unsigned char>(text[i + k]));
    else
      out.append(text, i, n);
    i += n;
  }
  return out;
}

}  // namespace scalehp
