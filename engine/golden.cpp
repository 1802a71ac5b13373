#include "golden.h"

#include <sys/stat.h>

#include <fstream>
#include <iterator>
#include <nlohmann/json.hpp>
#include <utility>

#include "error.h"
#include "hand_json.h"
#include "json_parse.h"
#include "npy.h"

namespace scalehp {
namespace {

bool file_exists(const std::string& path) {
  struct stat st;
  return ::stat(path.c_str(), &st) == 0 && S_ISREG(st.st_mode);
}

// [1, C, H, W] map -> [H·W, C] tokens.
HostTensor map_to_tokens(const HostTensor& m, const std::string& what) {
  if (m.shape.size() != 4 || m.dim(0) != 1) throw InputError(what + ": expected a [1, C, H, W] map");
  const int64_t C = m.dim(1), HW = m.dim(2) * m.dim(3);
  HostTensor t({HW, C});
  for (int64_t c = 0; c < C; ++c)
    for (int64_t i = 0; i < HW; ++i) t.f32()[i * C + c] = m.f32()[c * HW + i];
  return t;
}

// [K, 1 + 2J, n] hand-major tokens (scale, J 2D, J 3D per hand) -> the engine's
// stream-major rows (every scale token, then every 2D token, then every 3D one).
HostTensor hand_major_to_streams(const HostTensor& g, const std::string& what) {
  if (g.shape.size() != 3 || g.dim(1) % 2 != 1)
    throw InputError(what + ": expected [K, 1 + 2J, n] hand tokens");
  const int64_t K = g.dim(0), T = g.dim(1), n = g.dim(2), J = (T - 1) / 2;
  HostTensor t({K * T, n});
  auto row = [&](int64_t k, int64_t tok) {
    if (tok == 0) return k;
    if (tok <= J) return K + k * J + (tok - 1);
    return K + K * J + k * J + (tok - 1 - J);
  };
  for (int64_t k = 0; k < K; ++k)
    for (int64_t tok = 0; tok < T; ++tok)
      for (int64_t j = 0; j < n; ++j) t.f32()[row(k, tok) * n + j] = g.f32()[(k * T + tok) * n + j];
  return t;
}

// The reference keeps a leading batch dimension of 1 where the engine has none.
HostTensor flat_rows(HostTensor t, int64_t cols) {
  if (cols > 0 && t.numel() % cols == 0) t.shape = {t.numel() / cols, cols};
  return t;
}

bool starts_with(const std::string& s, const std::string& p) { return s.compare(0, p.size(), p) == 0; }
bool ends_with(const std::string& s, const std::string& p) {
  return s.size() >= p.size() && s.compare(s.size() - p.size(), p.size(), p) == 0;
}

}  // namespace

GoldenDir::GoldenDir(std::string dir) : dir_(std::move(dir)) {
  const std::string path = dir_ + "/golden.json";
  std::ifstream f(path);
  if (!f) throw InputError(path + ": cannot open (a directory written by `ref.py golden --out DIR`?)");
  try {
    const std::string text((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
    const nlohmann::json j = parse_json(text);
    const auto& K = j.at("K");
    K_ = {K.at(0).at(0).get<double>(), K.at(1).at(1).get<double>(), K.at(0).at(2).get<double>(),
          K.at(1).at(2).get<double>()};
    hand_layers_ = j.at("config").at("hand").at("layers").get<int>();
    config_ = j.at("config");
    precision_ = j.value("precision", std::string("float32"));
  } catch (const InputError& e) {  // a key given twice
    throw InputError(path + ": not a golden index: " + e.what());
  } catch (const nlohmann::json::exception& e) {
    throw InputError(path + ": not a golden index: " + json_io::parser_words(e));
  }
  if (hand_layers_ < 1) throw InputError(path + ": config.hand.layers must be at least 1");
}

std::optional<HostTensor> GoldenDir::stage(const std::string& name) const {
  const std::string last = "hand_layer" + std::to_string(hand_layers_ - 1);
  std::string file = name;
  if (name == "hand_j2d" || name == "hand_j3d" || name == "hand_scale") file = last + name.substr(4);
  const std::string path = dir_ + "/" + file + ".npy";
  if (!file_exists(path)) return std::nullopt;
  HostTensor t = read_npy(path, "golden " + file);
  if (starts_with(name, "backbone_out")) return map_to_tokens(t, path);
  if (starts_with(name, "hand_layer") && (ends_with(name, "_tokens") || ends_with(name, "_ref_xy")))
    return hand_major_to_streams(t, path);
  if (t.dtype == DType::I32) return t;
  const int64_t cols = t.shape.empty() ? 0 : t.shape.back();
  return flat_rows(std::move(t), cols);
}

HostTensor root_relative(const HostTensor& j3d) {
  HostTensor r(j3d.shape);
  const int64_t rows = j3d.numel() / 3;
  for (int64_t i = 0; i < rows; ++i)
    for (int a = 0; a < 3; ++a)
      r.f32()[i * 3 + a] = j3d.f32()[i * 3 + a] - j3d.f32()[(i - i % kNumJoints) * 3 + a];
  return r;
}

}  // namespace scalehp
