#version 450
#extension GL_GOOGLE_include_directive : require
// y = f(a) or y = a (+|*) b[i mod nb] (b broadcast over a's leading dims).
// Grid-stride loop over n elements; a and b are read as R32F texel buffers.
#include "gelu.glsl"

layout(local_size_x_id = 0) in;
layout(binding = 0) uniform samplerBuffer A;
layout(binding = 1) uniform samplerBuffer B;
layout(binding = 2) writeonly buffer Y { float y[]; };

layout(push_constant) uniform Push {
  uint n;      // elements in this dispatch
  uint nb;     // elements of b (binary ops)
  uint b0;     // index into b of element 0 (chunked dispatches)
  uint op;     // 0 add, 1 mul, 2 sigmoid, 3 inverse_sigmoid, 4 relu, 5 gelu, 6 exp
  float eps;   // inverse_sigmoid clamp
} p;

void main() {
  uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
  for (uint i = gl_GlobalInvocationID.x; i < p.n; i += stride) {
    float a = texelFetch(A, int(i)).x;
    float r;
    if (p.op == 0u) {
      r = a + texelFetch(B, int((p.b0 + i) % p.nb)).x;
    } else if (p.op == 1u) {
      r = a * texelFetch(B, int((p.b0 + i) % p.nb)).x;
    } else if (p.op == 2u) {
      r = 1.0 / (1.0 + exp(-a));
    } else if (p.op == 3u) {
      float x = clamp(a, 0.0, 1.0);
      r = log(max(x, p.eps) / max(1.0 - x, p.eps));
    } else if (p.op == 4u) {
      r = max(a, 0.0);
    } else if (p.op == 5u) {
      r = scalehp_gelu(a);
    } else {
      r = exp(a);
    }
    y[i] = r;
  }
}
