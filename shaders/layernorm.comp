#version 450
#extension GL_KHR_shader_subgroup_arithmetic : require
// y = (v - mean(v)) / sqrt(var(v) + eps) * gamma + beta, v = x (+ residual),
// over the last dimension. One row per workgroup of exactly one subgroup
// (KernelDesc::one_subgroup); two passes (mean, then the variance of the
// centred values) for fp32 accuracy on rows with a large mean.
layout(local_size_x_id = 0) in;
// Rows per workgroup: lavapipe pays ~1 us per workgroup, so each one loops.
layout(constant_id = 1) const int ROWS = 8;

layout(binding = 0) uniform samplerBuffer X;      // [M,C]
layout(binding = 1) uniform samplerBuffer Gamma;  // [C]
layout(binding = 2) uniform samplerBuffer Beta;   // [C]
layout(binding = 3) uniform samplerBuffer R;      // [M,C] residual
layout(binding = 4) writeonly buffer Y { float y[]; };

layout(push_constant) uniform Push {
  int M, C;
  int residual;  // 1: add R before normalizing
  float eps;
} p;

float v(int i) { return p.residual != 0 ? texelFetch(X, i).x + texelFetch(R, i).x : texelFetch(X, i).x; }

void do_row(const int row) {
  const int lane = int(gl_SubgroupInvocationID), step = int(gl_SubgroupSize);
  const int base = row * p.C;
  float s = 0.0;
  for (int c = lane; c < p.C; c += step) s += v(base + c);
  const float mean = subgroupAdd(s) / float(p.C);
  float q = 0.0;
  for (int c = lane; c < p.C; c += step) {
    float d = v(base + c) - mean;
    q += d * d;
  }
  const float inv = 1.0 / sqrt(subgroupAdd(q) / float(p.C) + p.eps);
  for (int c = lane; c < p.C; c += step)
    y[base + c] = (v(base + c) - mean) * inv * texelFetch(Gamma, c).x + texelFetch(Beta, c).x;
}

void main() {
  const int first = int(gl_WorkGroupID.x + gl_WorkGroupID.y * gl_NumWorkGroups.x) * ROWS;
  for (int row = first; row < min(first + ROWS, p.M); ++row) do_row(row);  // uniform across the workgroup
}
