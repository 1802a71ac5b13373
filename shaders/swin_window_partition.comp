#version 450
// Swin window partition: x[H·W, C] → windows[nW·ws², C]. The map is
// zero-padded at the bottom/right to Hp×Wp (multiples of ws) and rolled by
// −shift, so window token (wy·ws + ty, wx·ws + tx) of the shifted map reads
// padded-map token ((wy·ws+ty+shift) mod Hp, (wx·ws+tx+shift) mod Wp).
// One invocation per output row and 4 channels.
layout(local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer X { vec4 x4[]; };
layout(set = 0, binding = 1) writeonly buffer Out { vec4 out4[]; };

layout(push_constant) uniform Params {
  int H, W, C4, ws, shift, Hp, Wp;
} pc;

void main() {
  const int id = int(gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x + gl_GlobalInvocationID.x);
  const int N = pc.ws * pc.ws, nWx = pc.Wp / pc.ws;
  const int rows = (pc.Hp / pc.ws) * nWx * N;
  if (id >= rows * pc.C4) return;
  const int row = id / pc.C4, c = id % pc.C4;
  const int w = row / N, t = row % N;
  const int i = ((w / nWx) * pc.ws + t / pc.ws + pc.shift) % pc.Hp;
  const int j = ((w % nWx) * pc.ws + t % pc.ws + pc.shift) % pc.Wp;
  out4[id] = (i < pc.H && j < pc.W) ? x4[(i * pc.W + j) * pc.C4 + c] : vec4(0);
}
