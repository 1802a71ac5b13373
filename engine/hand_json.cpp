// JSON readers with messages that name the file and the element (hand_json.h).
#include "hand_json.h"

#include <algorithm>
#include <cmath>
#include <filesystem>

#include "error.h"
#include "file_bytes.h"
#include "json_parse.h"
#include "number_text.h"

namespace scalehp::json_io {

namespace {

[[noreturn]] void fail(const std::string& file, const std::string& where, const std::string& problem) {
  throw InputError(file + ": " + (where.empty() ? "" : where + ": ") + problem);
}

std::string kind(const nlohmann::json& j) { return j.type_name(); }

const nlohmann::json& array_of(const nlohmann::json& j, std::size_t n, const std::string& what,
                               const std::string& file, const std::string& where) {
  if (!j.is_array()) fail(file, where, "expected " + std::to_string(n) + " " + what + ", got " + kind(j));
  if (j.size() != n)
    fail(file, where, "expected " + std::to_string(n) + " " + what + ", got " + std::to_string(j.size()));
  return j;
}

const nlohmann::json& list(const nlohmann::json& j, const std::string& file, const std::string& where) {
  if (!j.is_array()) fail(file, where, "expected a list, got " + kind(j));
  return j;
}

std::string at(const std::string& where, std::size_t i) { return where + "[" + std::to_string(i) + "]"; }

// The first NaN, Infinity or -Infinity outside a string, with its line and
// column (of bytes, from 1), or "". JSON has no such numbers, but Python's
// json.dump writes them for floats that are not finite, and nlohmann's parser
// says only "invalid literal". tools/python's data.non_json_number, rule for rule.
std::string non_json_number(const std::string& text) {
  bool in_string = false;
  for (std::size_t i = 0; i < text.size(); ++i) {
    const char c = text[i];
    if (in_string) {
      if (c == '\\')
        ++i;
      else if (c == '"')
        in_string = false;
      continue;
    }
    if (c == '"') {
      in_string = true;
      continue;
    }
    for (const std::string word : {"-Infinity", "Infinity", "NaN"}) {
      if (text.compare(i, word.size(), word) != 0) continue;
      const std::size_t line =
          1 + std::size_t(std::count(text.begin(), text.begin() + std::ptrdiff_t(i), '\n'));
      const std::size_t newline = i == 0 ? std::string::npos : text.rfind('\n', i - 1);
      const std::size_t column = i - (newline == std::string::npos ? 0 : newline + 1) + 1;
      return word + " at line " + std::to_string(line) + ", column " + std::to_string(column) +
             " is not a JSON number (json.dump writes it for a float that is not finite)";
    }
  }
  return "";
}

}  // namespace

double number(const nlohmann::json& j, const std::string& file, const std::string& where) {
  if (!j.is_number()) fail(file, where, "expected a number, got " + kind(j));
  const double v = j.get<double>();
  if (!std::isfinite(v)) fail(file, where, "number is not finite");
  return v;
}

Eigen::VectorXd vector(const nlohmann::json& j, int n, const std::string& file, const std::string& where) {
  array_of(j, std::size_t(n), "numbers", file, where);
  Eigen::VectorXd v(n);
  for (int c = 0; c < n; ++c) v(c) = number(j[std::size_t(c)], file, at(where, std::size_t(c)));
  return v;
}

nlohmann::json load_file(const std::string& path) {
  std::error_code ec;
  if (std::filesystem::is_directory(path, ec)) throw InputError(path + ": is a directory, expected a JSON file");
  // Bounded as every file a user names is (read_file_bytes): `--K-json /dev/zero` or an endless
  // pipe was read until memory ran out.
  const std::vector<uint8_t> bytes = read_file_bytes(path, "JSON file");
  const std::string body(bytes.begin(), bytes.end());
  if (body.empty()) throw InputError(path + ": the JSON file is empty");
  // nlohmann's parser ends its input at a NUL byte: "[]\0[[...]]" read as [].
  if (const std::size_t nul = body.find('\0'); nul != std::string::npos)
    throw InputError(path + ": malformed JSON: a NUL byte at byte " + std::to_string(nul + 1) +
                     " (not JSON text)");
  try {
    return parse_json(body);
  } catch (const InputError& e) {  // a key given twice
    throw InputError(path + ": " + e.what());
  } catch (const nlohmann::json::exception& e) {
    // Parse errors and number overflow ("1e999").
    if (const std::string nan = non_json_number(body); !nan.empty())
      throw InputError(path + ": malformed JSON: " + nan);
    throw InputError(path + ": malformed JSON: " + parser_words(e));
  }
}

std::string parser_words(const nlohmann::json::exception& e) {
  std::string msg = e.what();
  if (const auto pos = msg.find("] "); msg.rfind("[json.exception.", 0) == 0 && pos != std::string::npos)
    msg = msg.substr(pos + 2);
  return printable(msg);
}

Eigen::MatrixXd matrix(const nlohmann::json& j, int rows, int cols, const std::string& file,
                       const std::string& where) {
  array_of(j, std::size_t(rows), "rows of " + std::to_string(cols) + " numbers", file, where);
  Eigen::MatrixXd m(rows, cols);
  for (int r = 0; r < rows; ++r) m.row(r) = vector(j[std::size_t(r)], cols, file, at(where, std::size_t(r)));
  return m;
}

Joints3d joints3(const nlohmann::json& j, const std::string& file, const std::string& where) {
  return matrix(j, kNumJoints, 3, file, where);
}

Joints2d joints2(const nlohmann::json& j, const std::string& file, const std::string& where) {
  return matrix(j, kNumJoints, 2, file, where);
}

Intrinsics<double> intrinsics(const nlohmann::json& j, const std::string& file, const std::string& where) {
  const Eigen::MatrixXd k = matrix(j, 3, 3, file, where);
  Intrinsics<double> K{k(0, 0), k(1, 1), k(0, 2), k(1, 2)};
  if (!(K.fx > 0) || !(K.fy > 0))
    fail(file, where,
         "focal lengths must be positive (fx = " + format_fixed(K.fx, 6) + ", fy = " + format_fixed(K.fy, 6) +
             ")");
  const double tol = 1e-9 * std::max(K.fx, K.fy);
  if (std::abs(k(0, 1)) > tol || std::abs(k(1, 0)) > tol || k(2, 0) != 0 || k(2, 1) != 0 || k(2, 2) != 1)
    fail(file, where, "expected a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew, last row 0 0 1)");
  return K;
}

std::vector<Joints3d> load_xyz_list(const std::string& path, bool allow_submission) {
  const nlohmann::json doc = load_file(path);
  const nlohmann::json* xyz = &list(doc, path, "");
  // The submission form [xyz_list, verts_list] nests one level deeper: its
  // [0][0] is a 21x3 array where a plain list's [0][0] is a joint [x, y, z].
  const bool submission = doc.size() == 2 && doc[0].is_array() && !doc[0].empty() && doc[0][0].is_array() &&
                          !doc[0][0].empty() && doc[0][0][0].is_array();
  std::string prefix;
  if (submission) {
    if (!allow_submission) fail(path, "", "expected a list of 21x3 joints, got a [xyz_list, verts_list] pair");
    list(doc[1], path, "[1] (verts_list)");
    if (doc[1].size() != doc[0].size())
      fail(path, "", "xyz_list has " + std::to_string(doc[0].size()) + " samples but verts_list has " +
                         std::to_string(doc[1].size()));
    xyz = &doc[0];
    prefix = "[0]";
  }
  std::vector<Joints3d> out;
  out.reserve(xyz->size());
  for (std::size_t i = 0; i < xyz->size(); ++i) {
    if ((*xyz)[i].is_null() && allow_submission)  // a prediction file: the synthetic data's words are not its
      fail(path, at(prefix, i),
           "null: a prediction file holds 21x3 joints for every sample, as FreiHAND's protocol has it (a "
           "missed hand's too)");
    if ((*xyz)[i].is_null())  // ref.py's data.py says it in the same words
      fail(path, at(prefix, i),
           "null, an image without a hand: this list holds one hand per sample (a synthetic dataset's "
           "xyz.json has null where its hands.json has no hand, and eval --data DIR reads hands.json)");
    out.push_back(joints3((*xyz)[i], path, at(prefix, i)));
  }
  return out;
}

std::vector<Intrinsics<double>> load_K_list(const std::string& path) {
  const nlohmann::json doc = load_file(path);
  list(doc, path, "");
  std::vector<Intrinsics<double>> out;
  out.reserve(doc.size());
  for (std::size_t i = 0; i < doc.size(); ++i) out.push_back(intrinsics(doc[i], path, at("", i)));
  return out;
}

void check_pixels(const double* v, int rows, int cols, const std::string& file, const std::string& where) {
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c)
      if (std::abs(v[r * cols + c]) > kMaxPixelCoordinate)
        fail(file, (rows == 1 ? where : at(where, std::size_t(r))) + "[" + std::to_string(c) + "]",
             format_general(v[r * cols + c]) +
                 " px is beyond any image (a pixel coordinate is within 1e+07 of 0)");
}

std::vector<std::vector<Box>> load_box_lists(const std::string& path) {
  const nlohmann::json doc = load_file(path);
  list(doc, path, "");
  std::vector<std::vector<Box>> out(doc.size());
  for (std::size_t i = 0; i < doc.size(); ++i) {
    const std::string wi = at("", i);
    nlohmann::json boxes = list(doc[i], path, wi);
    const bool lone = !boxes.empty() && boxes[0].is_number();
    if (lone) boxes = nlohmann::json::array({boxes});
    for (std::size_t b = 0; b < boxes.size(); ++b) {
      const std::string wb = lone ? wi : at(wi, b);
      const Eigen::VectorXd v = vector(boxes[b], 4, path, wb);
      const Box box{v(0), v(1), v(2), v(3)};
      check_pixels(box.data(), 1, 4, path, wb);
      if (box[2] < box[0] || box[3] < box[1]) fail(path, wb, "box must be [x0, y0, x1, y1] with x1 >= x0, y1 >= y0");
      out[i].push_back(box);
    }
  }
  return out;
}

std::string text(const nlohmann::json& j, int indent) {
  return j.dump(indent, ' ', false, nlohmann::json::error_handler_t::replace);
}

}  // namespace scalehp::json_io
