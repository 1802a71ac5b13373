#version 450
// Swin window reverse, the inverse of swin_window_partition: windows[nW·ws², C]
// → x[H·W, C]. Map token (i, j) sits at shifted-map position
// ((i−shift) mod Hp, (j−shift) mod Wp); padding rows are dropped.
// One invocation per output row and 4 channels.
layout(local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Windows { vec4 win4[]; };
layout(set = 0, binding = 1) writeonly buffer Out { vec4 out4[]; };

layout(push_constant) uniform Params {
  int H, W, C4, ws, shift, Hp, Wp;
} pc;

void main() {
  const int id = int(gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x + gl_GlobalInvocationID.x);
  if (id >= pc.H * pc.W * pc.C4) return;
  const int row = id / pc.C4, c = id % pc.C4;
  const int i = (row / pc.W - pc.shift + pc.Hp) % pc.Hp;
  const int j = (row % pc.W - pc.shift + pc.Wp) % pc.Wp;
  const int nWx = pc.Wp / pc.ws;
  const int w = (i / pc.ws) * nWx + j / pc.ws, t = (i % pc.ws) * pc.ws + j % pc.ws;
  out4[id] = win4[(w * pc.ws * pc.ws + t) * pc.C4 + c];
}
