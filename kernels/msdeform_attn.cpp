// msdeform_attn: Eigen reference (core and module) and Vulkan dispatch.
#include "msdeform_attn.h"

#include <cmath>
#include <string>

#include "error.h"

namespace scalehp {

MsDeformShape msdeform_shape(const RowMatrix& value, const std::vector<LevelShape>& levels, int heads,
                             int points, const RowMatrix& loc, const RowMatrix& weights) {
  MsDeformShape s;
  if (heads <= 0 || points <= 0) throw InputError("msdeform_attn: heads and points must be positive");
  if (levels.empty()) throw InputError("msdeform_attn: shapes must list at least one level");
  if (value.cols() % heads != 0)
    throw InputError("msdeform_attn: value has " + std::to_string(value.cols()) +
                     " columns, not a multiple of heads=" + std::to_string(heads));
  s.S = int(value.rows());
  s.M = heads;
  s.D = int(value.cols() / heads);
  s.L = int(levels.size());
  s.P = points;
  s.Lq = int(loc.rows());
  s.levels = levels;
  long total = 0;
  for (const LevelShape& l : levels) {
    if (l.H <= 0 || l.W <= 0) throw InputError("msdeform_attn: every level shape must be positive");
    s.level_start.push_back(int(total));
    total += long(l.H) * l.W;
  }
  if (total != s.S)
    throw InputError("msdeform_attn: the level shapes cover " + std::to_string(total) +
                     " tokens but value has S=" + std::to_string(s.S));
  const long samples = long(s.M) * s.L * s.P;
  if (loc.cols() != samples * 2)
    throw InputError("msdeform_attn: loc must be [Lq, M*L*P*2] = [Lq, " + std::to_string(samples * 2) + "]");
  if (weights.rows() != loc.rows() || weights.cols() != samples)
    throw InputError("msdeform_attn: weights must be [Lq, M*L*P] = [" + std::to_string(s.Lq) + ", " +
                     std::to_string(samples) + "]");
  return s;
}

RowMatrix msdeform_attn_reference(const RowMatrix& value, const std::vector<LevelShape>& levels, int heads,
                                  int points, const RowMatrix& loc, const RowMatrix& weights) {
  const MsDeformShape s = msdeform_shape(value, levels, heads, points, loc, weights);
  RowMatrix out = RowMatrix::Zero(s.Lq, Eigen::Index(s.M) * s.D);
  for (int q = 0; q < s.Lq; ++q)
    for (int m = 0; m < s.M; ++m)
      for (int l = 0; l < s.L; ++l) {
        const int H = s.levels[l].H, W = s.levels[l].W;
        for (int p = 0; p < s.P; ++p) {
          const int sample = (m * s.L + l) * s.P + p;
          const float x = loc(q, 2 * sample), y = loc(q, 2 * sample + 1);
          const float a = weights(q, sample);
          const float h = y * H - 0.5f, w = x * W - 0.5f;
          if (!(h > -1.f && w > -1.f && h < H && w < W)) continue;
          const int h0 = int(std::floor(h)), w0 = int(std::floor(w));
          const float lh = h - h0, lw = w - w0;
          const int ys[2] = {h0, h0 + 1}, xs[2] = {w0, w0 + 1};
          const float wy[2] = {1.f - lh, lh}, wx[2] = {1.f - lw, lw};
          for (int i = 0; i < 2; ++i)
            for (int j = 0; j < 2; ++j) {
              if (ys[i] < 0 || ys[i] >= H || xs[j] < 0 || xs[j] >= W) continue;
              const Eigen::Index token = s.level_start[l] + Eigen::Index(ys[i]) * W + xs[j];
              out.block(q, Eigen::Index(m) * s.D, 1, s.D) +=
                  (a * wy[i] * wx[j]) * value.block(token, Eigen::Index(m) * s.D, 1, s.D);
            }
        }
      }
  return out;
}

RowMatrix msdeform_locations_reference(const RowMatrix& offsets, const RowMatrix& reference, int ref_dim,
                                       const std::vector<LevelShape>& levels, int heads, int points) {
  const int L = int(levels.size());
  if (ref_dim != 2 && ref_dim != 4) throw InputError("msdeform_attn: reference points must be 2-d or 4-d");
  if (reference.rows() != offsets.rows() || reference.cols() != Eigen::Index(L) * ref_dim)
    throw InputError("msdeform_attn: reference must be [Lq, L*" + std::to_string(ref_dim) + "]");
  if (offsets.cols() != Eigen::Index(heads) * L * points * 2)
    throw InputError("msdeform_attn: sampling offsets must be [Lq, M*L*P*2]");
  RowMatrix loc(offsets.rows(), offsets.cols());
  for (Eigen::Index q = 0; q < offsets.rows(); ++q)
    for (int m = 0; m < heads; ++m)
      for (int l = 0; l < L; ++l)
        for (int p = 0; p < points; ++p) {
          const Eigen::Index i = 2 * ((Eigen::Index(m) * L + l) * points + p);
          const float rx = reference(q, l * ref_dim), ry = reference(q, l * ref_dim + 1);
          if (ref_dim == 2) {  // offsets are in pixels of level l: divide by (W_l, H_l)
            loc(q, i) = rx + offsets(q, i) / float(levels[l].W);
            loc(q, i + 1) = ry + offsets(q, i + 1) / float(levels[l].H);
          } else {  // offsets are fractions of the box's half size, spread over P points
            const float rw = reference(q, l * ref_dim + 2), rh = reference(q, l * ref_dim + 3);
            loc(q, i) = rx + offsets(q, i) / float(points) * rw * 0.5f;
            loc(q, i + 1) = ry + offsets(q, i + 1) / float(points) * rh * 0.5f;
          }
        }
  return loc;
}

RowMatrix msdeform_softmax_reference(const RowMatrix& logits, int group) {
  if (group <= 0 || logits.cols() % group != 0)
    throw InputError("msdeform_attn: attention logits are not a whole number of L*P groups");
  RowMatrix out(logits.rows(), logits.cols());
  for (Eigen::Index q = 0; q < logits.rows(); ++q)
    for (Eigen::Index g = 0; g < logits.cols(); g += group) {
      const auto in = logits.block(q, g, 1, group).array();
      const auto e = (in - in.maxCoeff()).exp();
      out.block(q, g, 1, group) = e / e.sum();
    }
  return out;
}

RowMatrix msdeform_module_reference(const RowMatrix& query, const RowMatrix& reference, int ref_dim,
                                    const RowMatrix& input, const std::vector<LevelShape>& levels, int heads,
                                    int points, const MsDeformWeights& w) {
  const int L = int(levels.size());
  auto linear = [](const RowMatrix& x, const RowMatrix& weight, const Vector& bias) {
    if (x.cols() != weight.cols() || bias.size() != weight.rows())
      throw InputError("msdeform_attn: a projection's weight does not match its input width");
    RowMatrix y = x * weight.transpose();
    y.rowwise() += bias.transpose();
    return y;
  };
  const RowMatrix value = linear(input, w.value_proj_w, w.value_proj_b);
  const RowMatrix offsets = linear(query, w.sampling_offsets_w, w.sampling_offsets_b);
  const RowMatrix logits = linear(query, w.attention_weights_w, w.attention_weights_b);
  const RowMatrix loc = msdeform_locations_reference(offsets, reference, ref_dim, levels, heads, points);
  const RowMatrix attn = msdeform_softmax_reference(logits, L * points);
  const RowMatrix core = msdeform_attn_reference(value, levels, heads, points, loc, attn);
  return linear(core, w.output_proj_w, w.output_proj_b);
}

}  // namespace scalehp
