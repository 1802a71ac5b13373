#pragma once
// Errors a user can act on. Bad input (files, shapes, arguments) throws
// InputError, which the command-line tool turns into one line and exit code 2;
// anything else that goes wrong (a Vulkan failure, an internal invariant)
// throws Error and exits with 1.
#include <stdexcept>
#include <string>

namespace scalehp {

struct Error : std::runtime_error {
  using std::runtime_error::runtime_error;
};

struct InputError : Error {
  using Error::Error;
};

}  // namespace scalehp
