#version 450
// Box refinement (SPEC §3 decoder, §5 hand decoder):
//   ref'[n, c] = sigmoid(delta[n, c] + inverse_sigmoid(ref[n, c]))  for c < r,
//   ref'[n, c] = ref[n, c]                                           for r ≤ c < 4,
// with inverse_sigmoid(x) = log(max(x, eps) / max(1 − x, eps)) after clamping
// x to [0, 1]. delta [N, r] (r = 4 for the detector, 2 for the hand decoder's
// xy), ref [N, 4]. One invocation per output value.
layout(local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Delta { float delta[]; };
layout(set = 0, binding = 1) readonly buffer Ref { float ref_box[]; };
layout(set = 0, binding = 2) writeonly buffer Out { float y[]; };

layout(push_constant) uniform Params {
  int N, r;
  float eps;
} pc;

void main() {
  const int id = int(gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x + gl_GlobalInvocationID.x);
  if (id >= pc.N * 4) return;
  const int n = id / 4, c = id % 4;
  const float x = clamp(ref_box[id], 0.0, 1.0);
  if (c >= pc.r) {
    y[id] = ref_box[id];
    return;
  }
  const float logit = log(max(x, pc.eps) / max(1.0 - x, pc.eps));
  y[id] = 1.0 / (1.0 + exp(-(delta[n * pc.r + c] + logit)));
}
