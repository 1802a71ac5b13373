#version 450
#extension GL_GOOGLE_include_directive : require
// 2-D sine position embedding of an H×W map (SPEC §3): token (i, j) gets
// [pos_y, pos_x], each F values, pos[2k] = sin(v·f_k), pos[2k+1] = cos(v·f_k)
// with v = (i+1)/(H+1e-6)·2π (resp. (j+1)/(W+1e-6)·2π) and f_k the inverse
// frequency 1/T^(2k/F) = hi[k/8]·lo[k%8], both tables computed in double on
// the host (one rounding more than a table of all F/2, which would not fit
// in push constants; F ≤ 128). Output [H·W, 2F].
// One invocation per (token, axis, k).
#include "sincos.glsl"
layout(local_size_x_id = 0) in;

layout(set = 0, binding = 0) writeonly buffer Out { vec2 out2[]; };     // [H·W, F] pairs

layout(push_constant) uniform Params {
  int H, W, F;
  float scale_y, scale_x;  // 2π/(H+1e-6), 2π/(W+1e-6)
  float lo[8], hi[8];       // T^(-2i/F), T^(-16j/F)
} pc;

void main() {
  const int id = int(gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x + gl_GlobalInvocationID.x);
  const int half_f = pc.F / 2;
  if (id >= pc.H * pc.W * pc.F) return;  // F pairs per token: half_f per axis
  const int token = id / pc.F, pair = id % pc.F;
  const int axis = pair / half_f, k = pair % half_f;
  const float v = axis == 0 ? float(token / pc.W + 1) * pc.scale_y : float(token % pc.W + 1) * pc.scale_x;
  out2[id] = sincos_accurate(v * (pc.hi[k / 8] * pc.lo[k % 8]));
}
