#version 450
#extension GL_GOOGLE_include_directive : require
// y = f(a), or y = a (+|*) b with b broadcast over a's leading dimensions.
// a is seen as [rows, cols] (binary: cols = b's element count, so b is indexed
// by the column alone, no modulo); each invocation handles one vec4 (VEC4,
// cols % 4 == 0) or one float. Reads through texel buffers, no loop.
#include "gelu.glsl"

layout(local_size_x_id = 0) in;
layout(constant_id = 1) const bool VEC4 = true;
// Rows per workgroup: lavapipe pays ~1 us per workgroup, so each one loops.
layout(constant_id = 2) const uint ROWS = 16u;

layout(binding = 0) uniform samplerBuffer A;
layout(binding = 1) uniform samplerBuffer B;
// Output as vec4 (VEC4) or float. A partial last vec4 writes into the
// tensor's padding: allocations are rounded up to 16 bytes.
layout(binding = 2) writeonly buffer Y { vec4 y4[]; };
layout(binding = 2) writeonly buffer Y1 { float y[]; };

layout(push_constant) uniform Push {
  uint cols, rows, n;  // n: elements of a in this dispatch (the last row may be partial)
  uint op;             // 0 add, 1 mul, 2 sigmoid, 3 inverse_sigmoid, 4 relu, 5 gelu, 6 exp
  float eps;           // inverse_sigmoid clamp
  uint bfull;          // 1: b has a's shape (indexed like a), 0: b is one row (broadcast)
} p;

vec4 unary(vec4 a) {
  if (p.op == 2u) return 1.0 / (1.0 + exp(-a));
  if (p.op == 3u) {
    vec4 x = clamp(a, 0.0, 1.0);
    return log(max(x, vec4(p.eps)) / max(1.0 - x, vec4(p.eps)));
  }
  if (p.op == 4u) return max(a, vec4(0.0));
  if (p.op == 5u) return vec4(scalehp_gelu(a.x), scalehp_gelu(a.y), scalehp_gelu(a.z), scalehp_gelu(a.w));
  return exp(a);
}

void main() {
  const uint W = VEC4 ? 4u : 1u;
  const uint col = gl_GlobalInvocationID.x * W;
  if (col >= p.cols) return;
  vec4 b = vec4(0.0);
  if (p.op <= 1u && p.bfull == 0u) b = VEC4 ? texelFetch(B, int(col / 4u)) : vec4(texelFetch(B, int(col)).x);
  const uint row0 = gl_WorkGroupID.y * ROWS;
  for (uint row = row0; row < min(row0 + ROWS, p.rows); ++row) {
    const uint i = row * p.cols + col;
    if (i >= p.n) return;
    vec4 a = VEC4 ? texelFetch(A, int(i / 4u)) : vec4(texelFetch(A, int(i)).x);
    if (p.bfull != 0u) b = VEC4 ? texelFetch(B, int(i / 4u)) : vec4(texelFetch(B, int(i)).x);
    vec4 r = p.op == 0u ? a + b : p.op == 1u ? a * b : unary(a);
    if (VEC4)
      y4[i / 4u] = r;
    else
      y[i] = r.x;
  }
}
