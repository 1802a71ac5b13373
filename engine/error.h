#pragma once
// Errors a user can act on. Bad input (files, shapes, arguments) throws
// InputError, which the command-line tool turns into one line and exit code 2;
// anything else that goes wrong (a Vulkan failure, an internal invariant)
// throws Error and exits with 1.
#include <cerrno>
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

}  // namespace scalehp
