#version 450
#extension GL_GOOGLE_include_directive : require
// Sine embedding of 2-d / 4-d reference boxes (Grounding DINO's
// gen_sineembed_for_position): every coordinate v·2π embedded with F values
// (sin/cos interleaved, inverse frequencies hi[k/8]·lo[k%8] from the host,
// F ≤ 128), in the order (y, x) or (y, x, w, h). boxes [N, dims] →
// [N, dims·F]. One invocation per (box, coordinate, k).
#include "sincos.glsl"
layout(local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Boxes { float boxes[]; };
layout(set = 0, binding = 1) writeonly buffer Out { vec2 out2[]; };

layout(push_constant) uniform Params {
  int N, dims, F;
  float lo[8], hi[8];  // T^(-2i/F), T^(-16j/F)
} pc;

void main() {
  const int id = int(gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x + gl_GlobalInvocationID.x);
  const int half_f = pc.F / 2;
  if (id >= pc.N * pc.dims * half_f) return;
  const int n = id / (pc.dims * half_f), rest = id % (pc.dims * half_f);
  const int c = rest / half_f, k = rest % half_f;
  const int src = c == 0 ? 1 : (c == 1 ? 0 : c);  // y, x, w, h
  const float v = boxes[n * pc.dims + src] * 6.2831853071795865;
  out2[id] = sincos_accurate(v * (pc.hi[k / 8] * pc.lo[k % 8]));
}
