#pragma once
// Readers for the JSON files the solver and the evaluation read: FreiHAND's
// `*_xyz.json` (list of 21x3, metres) and `*_K.json` (list of 3x3), prediction
// files (the same list, or FreiHAND's [xyz_list, verts_list] submission), and
// plain matrices inside larger documents. Every problem is an InputError that
// names the file and the place: "pred.json: [3][20]: expected 3 numbers, got 2".
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "metrics.h"
#include "solver.h"

namespace scalehp::json_io {

// Parses a whole file; a missing file or malformed JSON names the file.
nlohmann::json load_file(const std::string& path);

// nlohmann's message without its "[json.exception.parse_error.101] ", printable.
std::string parser_words(const nlohmann::json::exception& e);

// A finite number, and a list of n finite numbers, at `where`.
double number(const nlohmann::json& j, const std::string& file, const std::string& where);
Eigen::VectorXd vector(const nlohmann::json& j, int n, const std::string& file, const std::string& where);

// A rows x cols matrix of finite numbers at `where` ("hands[2].joints_2d").
// Errors are "<file>: <where>...: <problem>".
Eigen::MatrixXd matrix(const nlohmann::json& j, int rows, int cols, const std::string& file,
                       const std::string& where);
Joints3d joints3(const nlohmann::json& j, const std::string& file, const std::string& where);
Joints2d joints2(const nlohmann::json& j, const std::string& file, const std::string& where);

// No image is this many pixels wide: a pixel coordinate (a box corner, a 2D joint) beyond
// it is refused, where 1e300 made a box's area inf and its IoU NaN (a miss), and a 2D
// error inf. tools/python's data.MAX_PIXEL_COORDINATE.
constexpr double kMaxPixelCoordinate = 1e7;
// InputError "<file>: <where>[r][c]: V px is beyond any image ..." for the first element of
// the rows x cols values (row-major) beyond kMaxPixelCoordinate; [c] alone where rows is 1.
void check_pixels(const double* v, int rows, int cols, const std::string& file, const std::string& where);

// [[fx,0,cx],[0,fy,cy],[0,0,1]]: finite, positive focal lengths, no skew.
Intrinsics<double> intrinsics(const nlohmann::json& j, const std::string& file, const std::string& where);

// A FreiHAND-style list of 21x3 joints; `allow_submission` also accepts
// [xyz_list, verts_list] (vertices are checked for count only).
std::vector<Joints3d> load_xyz_list(const std::string& path, bool allow_submission);
std::vector<Intrinsics<double>> load_K_list(const std::string& path);

// Per image a list of boxes [x0, y0, x1, y1] (a lone box is a list of one).
std::vector<std::vector<Box>> load_box_lists(const std::string& path);

// The JSON text of `j` (indented by `indent`, or on one line), with any invalid
// UTF-8 in its strings replaced by U+FFFD instead of thrown: file names are
// bytes on Linux, and one in Latin-1 must not end a run.
std::string text(const nlohmann::json& j, int indent = -1);

}  // namespace scalehp::json_io
