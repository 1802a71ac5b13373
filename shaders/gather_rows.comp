#version 450
// Row gather for query selection: out[i, :] = x[idx[i], :]. An index outside
// [0, S) gives a row of NaN, never a read outside x: the CPU reference refuses
// such an index, and a NaN row is what the engine's finite checks name (a zero
// row would pass as data). One invocation per output element.
layout(local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer X { float x[]; };
layout(set = 0, binding = 1) readonly buffer Idx { int idx[]; };
layout(set = 0, binding = 2) writeonly buffer Out { float y[]; };

layout(push_constant) uniform Params {
  int K, C, S;
} pc;

void main() {
  const int id = int(gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x + gl_GlobalInvocationID.x);
  if (id >= pc.K * pc.C) return;
  const int r = id / pc.C, c = id % pc.C;
  const int src = idx[r];
  y[id] = (src >= 0 && src < pc.S) ? x[src * pc.C + c] : uintBitsToFloat(0x7fc00000u);
}
