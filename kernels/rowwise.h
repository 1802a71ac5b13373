#pragma once
// Shared by the one-row-per-subgroup ops (layernorm, softmax): the grid for
// `rows` workgroups and the subgroup width that the shaders' local_size takes.
#include <algorithm>
#include <cstdint>

#include "vk_context.h"

namespace scalehp {

// Rows each workgroup loops over (lavapipe pays ~1 us per workgroup).
constexpr int kRowsPerGroup = 8;

struct RowGrid {
  uint32_t x, y;
};

inline RowGrid row_grid(const Context& ctx, int64_t rows) {
  uint32_t x = uint32_t(std::min<int64_t>(rows, ctx.info().max_workgroup_count[0]));
  return {x, uint32_t((rows + x - 1) / x)};
}

inline uint32_t subgroup_width(const Context& ctx) {
  return ctx.info().subgroup_size ? ctx.info().subgroup_size : 32;
}

}  // namespace scalehp
