// Exact (erf) GELU, x * Phi(x) = 0.5 * x * erfc(-x / sqrt(2)). GLSL has no
// erf; erfc below is the Chebyshev-fitted form of Numerical Recipes (erfcc),
// whose relative error is below 1.2e-7 everywhere, so GELU keeps fp32
// relative accuracy on both signs (a plain erf fit would lose it for x << 0).
float scalehp_erfc(float z) {
  float a = abs(z);
  float t = 1.0 / (1.0 + 0.5 * a);
  float r = t * exp(-a * a - 1.26551223 +
                    t * (1.00002368 +
                    t * (0.37409196 +
                    t * (0.09678418 +
                    t * (-0.18628806 +
                    t * (0.27886807 +
                    t * (-1.13520398 +
                    t * (1.48851587 +
                    t * (-0.82215223 +
                    t * 0.17087277)))))))));
  return z >= 0.0 ? r : 2.0 - r;
}

float scalehp_gelu(float x) { return 0.5 * x * scalehp_erfc(-0.70710678118654752 * x); }
