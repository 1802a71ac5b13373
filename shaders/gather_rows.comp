#version 450
// Row gather for query selection: out[i, :] = x[idx[i], :]. The indices were
// range-checked on the host. One invocation per output element.
layout(local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer X { float x[]; };
layout(set = 0, binding = 1) readonly buffer Idx { int idx[]; };
layout(set = 0, binding = 2) writeonly buffer Out { float y[]; };

layout(push_constant) uniform Params {
  int K, C;
} pc;

void main() {
  const int id = int(gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x + gl_GlobalInvocationID.x);
  if (id >= pc.K * pc.C) return;
  const int r = id / pc.C, c = id % pc.C;
  y[id] = x[idx[r] * pc.C + c];
}
