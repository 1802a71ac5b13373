#include "version.h"

namespace scalehp {
const char* version() { return SCALEHP_VERSION; }
}  // namespace scalehp
