// sin and cos of one argument, accurate to a few ulp for |x| up to ~1e4.
// Vulkan only bounds the built-in sin/cos to 2^-11 absolute error, so the
// position embeddings use this instead: Cody–Waite reduction by π/2 with a
// two-part constant, then Taylor polynomials on |r| ≤ π/4 (truncation error
// below 1e-9).
vec2 sincos_accurate(float x) {
  const float k = round(x * 0.63661977236758134);  // 2/π
  float r = fma(k, -1.5707963705062866, x);        // π/2 rounded to float
  r = fma(k, 4.371139000186243e-8, r);             // minus the rounding of π/2
  const float r2 = r * r;
  const float s = r + r * r2 * (-1.0 / 6.0 + r2 * (1.0 / 120.0 + r2 * (-1.0 / 5040.0 + r2 * (1.0 / 362880.0))));
  const float c = 1.0 + r2 * (-0.5 + r2 * (1.0 / 24.0 + r2 * (-1.0 / 720.0 + r2 * (1.0 / 40320.0 +
                  r2 * (-1.0 / 3628800.0)))));
  const int quadrant = int(k) & 3;
  if (quadrant == 0) return vec2(s, c);
  if (quadrant == 1) return vec2(c, -s);
  if (quadrant == 2) return vec2(-s, -c);
  return vec2(-c, s);
}
