// Exact GELU on the CPU (kernels/gelu.h).
#include "gelu.h"

#include <algorithm>

#include "eigen_types.h"

namespace scalehp {

void gelu(const float* x, float* y, int64_t n) {
  constexpr int64_t kChunk = 512;  // doubles that stay in L1 between the passes
  Eigen::Array<double, kChunk, 1> z, a, t, r;  // on the stack: no allocation per call
  for (int64_t i0 = 0; i0 < n; i0 += kChunk) {
    const int64_t m = std::min(kChunk, n - i0);
    const auto xd = Eigen::Map<const Eigen::ArrayXf>(x + i0, m).cast<double>();
    z.head(m) = xd * -0.70710678118654752440;  // erfc's argument −x/√2
    a.head(m) = z.head(m).abs();
    t.head(m) = 1.0 / (1.0 + 0.5 * a.head(m));
    const auto tt = t.head(m);
    r.head(m) =
        -1.26551223 +
        tt * (1.00002368 +
              tt * (0.37409196 +
                    tt * (0.09678418 +
                          tt * (-0.18628806 +
                                tt * (0.27886807 +
                                      tt * (-1.13520398 +
                                            tt * (1.48851587 + tt * (-0.82215223 + tt * 0.17087277))))))));
    r.head(m) = tt * (r.head(m) - a.head(m) * a.head(m)).exp();  // erfc(|z|)
    r.head(m) = (z.head(m) >= 0.0).select(r.head(m), 2.0 - r.head(m));
    Eigen::Map<Eigen::ArrayXf>(y + i0, m) = (0.5 * xd * r.head(m)).cast<float>();
  }
}

}  // namespace scalehp
