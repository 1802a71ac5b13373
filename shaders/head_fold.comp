#version 450
// head_fold (kernels/head_fold.cpp): one output element per invocation, a dot
// product over the D columns of its head.
//   y[h·T + t, n] = scale · Σ_j x[t, h·D + j] · w[h·D + j, n]     (w [H·D, N])
//   transposed: y[n, h·T + t] = scale · Σ_j w[n, h·D + j] · x[t, h·D + j]
// times s[n] where the factor s is given (has_s).
layout(local_size_x_id = 0) in;
layout(binding = 0) uniform samplerBuffer X;  // [T, H·D]
layout(binding = 1) uniform samplerBuffer W;  // [H·D, N] or [N, H·D]
layout(binding = 2) uniform samplerBuffer S;  // [N], or a dummy
layout(binding = 3) writeonly buffer Y { float y[]; };

layout(push_constant) uniform Push {
  int T, H, D, N, transposed, has_s;
  float scale;
} p;

void main() {
  const int id = int(gl_GlobalInvocationID.y * gl_NumWorkGroups.x * gl_WorkGroupSize.x + gl_GlobalInvocationID.x);
  const int HT = p.H * p.T, E = p.H * p.D;
  if (id >= HT * p.N) return;
  // Row-major output position: (h·T + t, n), or (n, h·T + t) transposed.
  const int n = p.transposed != 0 ? id / HT : id % p.N;
  const int ht = p.transposed != 0 ? id % HT : id / p.N;
  const int h = ht / p.T, t = ht % p.T;
  const int x0 = t * E + h * p.D;
  float s = 0.0;
  if (p.transposed != 0) {
    const int w0 = n * E + h * p.D;
    for (int j = 0; j < p.D; ++j) s += texelFetch(X, x0 + j).x * texelFetch(W, w0 + j).x;
  } else {
    const int w0 = h * p.D * p.N + n;
    for (int j = 0; j < p.D; ++j) s += texelFetch(X, x0 + j).x * texelFetch(W, w0 + j * p.N).x;
  }
  y[id] = p.scale * s * (p.has_s != 0 ? texelFetch(S, n).x : 1.0);
}
