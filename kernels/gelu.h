#pragma once
// Exact (erf) GELU on the CPU: x · Φ(x) = 0.5 · x · erfc(−x/√2).
//
// erfc is the Chebyshev-fitted form of Numerical Recipes (erfcc, fractional
// error below 1.2e-7 everywhere), the same fit as shaders/gelu.glsl, but
// evaluated in double precision, argument included, with Eigen's vectorized
// exp. Checked over every float in [−14, 14] against a long-double erfc
// (docs/DECISIONS.md): at most 2.25 ulp of the float result, where the float
// formula 0.5f·x·std::erfc(−x/√2f) reached 200 ulp for x ≪ 0 (the rounded
// argument's error grows with x² in erfc's exponent), at a tenth of the time.
// Beyond ±14 the result is x (x > 0) or below the smallest normal float.
#include <cstdint>

namespace scalehp {

// y[i] = GELU(x[i]) for i < n; y may be x.
void gelu(const float* x, float* y, int64_t n);

}  // namespace scalehp
