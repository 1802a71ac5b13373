// Sine position embeddings: Eigen references and Vulkan dispatch.
#include "pos_sine.h"

#include <cmath>
#include <string>

#include "error.h"

namespace scalehp {
namespace {

constexpr double kTwoPi = 6.283185307179586;

// Writes the `feats` values of one coordinate v (already scaled by 2π).
template <typename Row>
void embed(Row&& out, double v, int feats, double temperature) {
  for (int k = 0; k < feats; k += 2) {
    const double a = v / std::pow(temperature, double(k) / feats);
    out(k) = float(std::sin(a));
    if (k + 1 < feats) out(k + 1) = float(std::cos(a));
  }
}

void check_feats(int feats) {
  if (feats <= 0 || feats % 2 != 0) throw InputError("pos_sine: feats must be a positive even number");
}

}  // namespace

RowMatrix pos_sine2d_reference(int H, int W, int feats, float temperature) {
  check_feats(feats);
  if (H <= 0 || W <= 0) throw InputError("pos_sine2d: H and W must be positive");
  RowMatrix out(Eigen::Index(H) * W, 2 * feats);
  const double eps = 1e-6;
  for (int i = 0; i < H; ++i)
    for (int j = 0; j < W; ++j) {
      const Eigen::Index t = Eigen::Index(i) * W + j;
      embed(out.row(t).segment(0, feats), (i + 1) / (H + eps) * kTwoPi, feats, temperature);
      embed(out.row(t).segment(feats, feats), (j + 1) / (W + eps) * kTwoPi, feats, temperature);
    }
  return out;
}

RowMatrix pos_sine_boxes_reference(const RowMatrix& boxes, int feats, float temperature) {
  check_feats(feats);
  const int dims = int(boxes.cols());
  if (dims != 2 && dims != 4) throw InputError("pos_sine_boxes: boxes must be [N, 2] or [N, 4]");
  static const int kOrder[4] = {1, 0, 2, 3};  // y, x, w, h
  RowMatrix out(boxes.rows(), Eigen::Index(feats) * dims);
  for (Eigen::Index n = 0; n < boxes.rows(); ++n)
    for (int c = 0; c < dims; ++c)
      embed(out.row(n).segment(Eigen::Index(c) * feats, feats), double(boxes(n, kOrder[c])) * kTwoPi, feats,
            temperature);
  return out;
}

}  // namespace scalehp
