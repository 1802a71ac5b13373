#version 450
// Swin patch merging gather: x[H·W, C] → [⌈H/2⌉·⌈W/2⌉, 4C], the concat of the
// 2×2 phases (0,0), (1,0), (0,1), (1,1) as (row, column) offsets, with zero
// padding when H or W is odd. One invocation per output row and 4 channels.
layout(local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer X { vec4 x4[]; };
layout(set = 0, binding = 1) writeonly buffer Out { vec4 out4[]; };

layout(push_constant) uniform Params {
  int H, W, C4;
} pc;

void main() {
  const int id = int(gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x + gl_GlobalInvocationID.x);
  const int Ho = (pc.H + 1) / 2, Wo = (pc.W + 1) / 2;
  if (id >= Ho * Wo * 4 * pc.C4) return;
  const int row = id / (4 * pc.C4), rest = id % (4 * pc.C4);
  const int phase = rest / pc.C4, c = rest % pc.C4;
  const int i = 2 * (row / Wo) + (phase & 1), j = 2 * (row % Wo) + (phase >> 1);
  out4[id] = (i < pc.H && j < pc.W) ? x4[(i * pc.W + j) * pc.C4 + c] : vec4(0);
}
