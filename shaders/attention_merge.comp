#version 450
// The key splits of attention.comp (SPLIT 1) combined: per output texel,
// out = Σ_s 2^(m_s − M)·part_s / Σ_s 2^(m_s − M)·l_s with M = max_s m_s (scores
// in base 2). A split whose every score was −∞ has m = −∞ and l = 0 and adds
// nothing; a query with no finite score at all gets zeros, as unsplit.
//
// Layouts: PART [B·splits·Lq, H·D] (rows of split s of sequence b start at
// (b·splits + s)·Lq), ML [B·splits·Lq, H] as (m, l), the output [B·Lq, H·D].
layout(local_size_x = 64) in;
layout(set = 0, binding = 0) readonly buffer Part { vec4 part4[]; };
layout(set = 0, binding = 1) readonly buffer ML { vec2 ml[]; };
layout(set = 0, binding = 2) writeonly buffer Out { vec4 out4[]; };

layout(push_constant) uniform Params {
  int rows;    // B·Lq
  int Lq, heads, splits;
  int row4;    // texels per row (H·D/4)
  int head4;   // texels per head (D/4)
} pc;

#define NEG_INF uintBitsToFloat(0xff800000u)

void main() {
  const int t = int(gl_GlobalInvocationID.x);
  const int r = int(gl_GlobalInvocationID.y) + int(gl_GlobalInvocationID.z) * 65535;
  if (t >= pc.row4 || r >= pc.rows) return;
  const int b = r / pc.Lq, q = r % pc.Lq, head = t / pc.head4;
  const int row0 = b * pc.splits * pc.Lq + q;  // row of split 0
  float M = NEG_INF;
  for (int s = 0; s < pc.splits; ++s) M = max(M, ml[(row0 + s * pc.Lq) * pc.heads + head].x);
  vec4 acc = vec4(0);
  float L = 0.0;
  if (M != NEG_INF) {
    for (int s = 0; s < pc.splits; ++s) {
      const int row = row0 + s * pc.Lq;
      const vec2 e = ml[row * pc.heads + head];
      const float w = exp2(e.x - M);  // 0 for a split with m = −∞
      L += w * e.y;
      acc += w * part4[row * pc.row4 + t];
    }
  }
  out4[r * pc.row4 + t] = L > 0.0 ? acc / L : vec4(0);
}
