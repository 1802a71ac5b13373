#pragma once

namespace scalehp {
// The project's version, "MAJOR.MINOR.PATCH".
const char* version();
}  // namespace scalehp
