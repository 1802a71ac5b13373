#version 450
// GroupNorm of one image x[C, H·W]: one workgroup per group. Two passes over
// the group's (C/G)·H·W values (mean, then the mean squared deviation, which
// is exact where E[x²] − E[x]² would cancel), compensated per-invocation sums
// and a shared-memory tree across the workgroup; then the affine write.
layout(local_size_x_id = 0) in;  // a power of two
const uint WG = gl_WorkGroupSize.x;

layout(set = 0, binding = 0) readonly buffer X { float x[]; };
layout(set = 0, binding = 1) readonly buffer Gamma { float gamma[]; };
layout(set = 0, binding = 2) readonly buffer Beta { float beta[]; };
layout(set = 0, binding = 3) writeonly buffer Out { float y[]; };

layout(push_constant) uniform Params {
  int C, HW, groups;
  float eps;
} pc;

shared float partial[WG];

float workgroup_sum(float v) {
  const uint lane = gl_LocalInvocationID.x;
  partial[lane] = v;
  barrier();
  for (uint stride = WG / 2; stride > 0; stride /= 2) {
    if (lane < stride) partial[lane] += partial[lane + stride];
    barrier();
  }
  const float total = partial[0];
  barrier();  // partial[] is reused by the next call
  return total;
}

void main() {
  const int g = int(gl_WorkGroupID.x);
  const int per = pc.C / pc.groups;
  const int n = per * pc.HW;
  const int first = g * n;  // channels of a group are consecutive rows
  const int lane = int(gl_LocalInvocationID.x);

  precise float s = 0.0, comp = 0.0;
  for (int i = lane; i < n; i += int(WG)) {
    precise float yv = x[first + i] - comp;
    precise float t = s + yv;
    comp = (t - s) - yv;
    s = t;
  }
  const float mean = workgroup_sum(s) / float(n);

  s = 0.0;
  comp = 0.0;
  for (int i = lane; i < n; i += int(WG)) {
    const float d = x[first + i] - mean;
    precise float yv = d * d - comp;
    precise float t = s + yv;
    comp = (t - s) - yv;
    s = t;
  }
  const float var = workgroup_sum(s) / float(n);
  const float inv = inversesqrt(var + pc.eps);

  for (int i = lane; i < n; i += int(WG)) {
    const int c = g * per + i / pc.HW;
    y[first + i] = (x[first + i] - mean) * inv * gamma[c] + beta[c];
  }
}
