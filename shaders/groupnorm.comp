#version 450
#extension GL_KHR_shader_subgroup_arithmetic : require
#extension GL_EXT_control_flow_attributes : require
// GroupNorm of one image, x[C, H·W] (LAYOUT 0) or token-major x[H·W, C]
// (LAYOUT 1, the layout of the backbone's outputs): one workgroup (one
// subgroup) per group of C/G consecutive channels.
// Two passes over the group's (C/G)·H·W values (the mean, then the mean
// squared deviation, which does not cancel as E[x²] − E[x]² would), each lane
// summing with Kahan compensation before subgroupAdd; then the affine write.
// The second pass also sums the deviations from the float mean m: their mean
// c is what m's rounding left out (m of values near 1e4 is off by up to 5e-4,
// 1e-3 of a spread of 1, where the CPU's double mean is exact), so the
// deviations are x − m − c and the variance E[(x − m)²] − c².
// Each pass of a loop takes UNROLL values per lane (lane + k·WG, unrolled):
// llvmpipe stops an invocation's loops after 65535 iterations in all
// (docs/ENGINE.md), which one value per pass reached at a 1280-px square
// image's stride-8 level (8 channels × 25600 tokens per group, 8 lanes).
layout(local_size_x_id = 0) in;  // one subgroup
layout(constant_id = 1) const int LAYOUT = 0;
const uint WG = gl_WorkGroupSize.x;
const int UNROLL = 16;

layout(set = 0, binding = 0) uniform samplerBuffer X;  // R32F
layout(set = 0, binding = 1) readonly buffer Gamma { float gamma[]; };
layout(set = 0, binding = 2) readonly buffer Beta { float beta[]; };
layout(set = 0, binding = 3) writeonly buffer Out { float y[]; };

layout(push_constant) uniform Params {
  int C, HW, groups;
  float eps;
} pc;

int per_group;  // channels per group

// Address and channel of the i-th value of group g.
int addr(int g, int i) {
  if (LAYOUT == 0) return g * per_group * pc.HW + i;
  return (i / per_group) * pc.C + g * per_group + i % per_group;
}
int channel(int g, int i) { return LAYOUT == 0 ? g * per_group + i / pc.HW : g * per_group + i % per_group; }

void main() {
  const int g = int(gl_WorkGroupID.x);
  per_group = pc.C / pc.groups;
  const int n = per_group * pc.HW;
  const int lane = int(gl_LocalInvocationID.x);

  const int step = int(WG) * UNROLL;

  precise float s = 0.0, comp = 0.0;
  for (int i0 = lane; i0 < n; i0 += step) {
    [[unroll]] for (int k = 0; k < UNROLL; ++k) {
      const int i = i0 + k * int(WG);
      if (i < n) {
        precise float yv = texelFetch(X, addr(g, i)).x - comp;
        precise float t = s + yv;
        comp = (t - s) - yv;
        s = t;
      }
    }
  }
  const float mean = subgroupAdd(s) / float(n);

  s = 0.0;
  comp = 0.0;
  precise float sd = 0.0, comp_d = 0.0;
  for (int i0 = lane; i0 < n; i0 += step) {
    [[unroll]] for (int k = 0; k < UNROLL; ++k) {
      const int i = i0 + k * int(WG);
      if (i < n) {
        const float d = texelFetch(X, addr(g, i)).x - mean;
        precise float yv = d * d - comp;
        precise float t = s + yv;
        comp = (t - s) - yv;
        s = t;
        precise float dv = d - comp_d;
        precise float td = sd + dv;
        comp_d = (td - sd) - dv;
        sd = td;
      }
    }
  }
  const float shift = subgroupAdd(sd) / float(n);  // c: the mean's rounding
  const float var = max(subgroupAdd(s) / float(n) - shift * shift, 0.0);
  const float inv = inversesqrt(var + pc.eps);

  for (int i0 = lane; i0 < n; i0 += step) {
    [[unroll]] for (int k = 0; k < UNROLL; ++k) {
      const int i = i0 + k * int(WG);
      if (i < n) {
        const int c = channel(g, i);
        y[addr(g, i)] = ((texelFetch(X, addr(g, i)).x - mean) - shift) * inv * gamma[c] + beta[c];
      }
    }
  }
}
