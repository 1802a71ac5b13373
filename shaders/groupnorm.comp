#version 450
#extension GL_KHR_shader_subgroup_arithmetic : require
// GroupNorm of one image x[C, H·W]: one workgroup (one subgroup) per group.
// Two passes over the group's (C/G)·H·W values (the mean, then the mean
// squared deviation, which does not cancel as E[x²] − E[x]² would), each lane
// summing with Kahan compensation before subgroupAdd; then the affine write.
layout(local_size_x_id = 0) in;  // one subgroup
const uint WG = gl_WorkGroupSize.x;

layout(set = 0, binding = 0) uniform samplerBuffer X;  // R32F
layout(set = 0, binding = 1) readonly buffer Gamma { float gamma[]; };
layout(set = 0, binding = 2) readonly buffer Beta { float beta[]; };
layout(set = 0, binding = 3) writeonly buffer Out { float y[]; };

layout(push_constant) uniform Params {
  int C, HW, groups;
  float eps;
} pc;

void main() {
  const int g = int(gl_WorkGroupID.x);
  const int per = pc.C / pc.groups;
  const int n = per * pc.HW;
  const int first = g * n;  // channels of a group are consecutive rows
  const int lane = int(gl_LocalInvocationID.x);

  precise float s = 0.0, comp = 0.0;
  for (int i = lane; i < n; i += int(WG)) {
    precise float yv = texelFetch(X, first + i).x - comp;
    precise float t = s + yv;
    comp = (t - s) - yv;
    s = t;
  }
  const float mean = subgroupAdd(s) / float(n);

  s = 0.0;
  comp = 0.0;
  for (int i = lane; i < n; i += int(WG)) {
    const float d = texelFetch(X, first + i).x - mean;
    precise float yv = d * d - comp;
    precise float t = s + yv;
    comp = (t - s) - yv;
    s = t;
  }
  const float var = subgroupAdd(s) / float(n);
  const float inv = inversesqrt(var + pc.eps);

  for (int i = lane; i < n; i += int(WG)) {
    const int c = g * per + i / pc.HW;
    y[first + i] = (texelFetch(X, first + i).x - mean) * inv * gamma[c] + beta[c];
  }
}
