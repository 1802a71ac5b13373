#pragma once
// Workgroup counts for shaders that index a flat range of invocations as
// id = gid.y · (groups_x · wg) + gid.x, so that counts above the 65535
// workgroups a dimension may have (maxComputeWorkGroupCount) still fit.
#include <algorithm>
#include <cstdint>

namespace scalehp {

struct Grid {
  uint32_t x, y;
};

inline Grid flat_grid(int64_t invocations, uint32_t workgroup) {
  const int64_t groups = std::max<int64_t>(1, (invocations + workgroup - 1) / workgroup);
  const int64_t x = std::min<int64_t>(groups, 65535);
  return {uint32_t(x), uint32_t((groups + x - 1) / x)};
}

inline uint32_t ceil_div(int64_t a, int64_t b) { return uint32_t((a + b - 1) / b); }

}  // namespace scalehp
