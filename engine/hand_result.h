#pragma once
// What the engine returns for every hand in an image (SPEC §1).
#include <array>
#include <nlohmann/json.hpp>  // to_json returns one: callers need the whole type
#include <vector>

#include "solver.h"  // kNumJoints

namespace scalehp {

// FreiHAND's bones, each (parent, child): thumb 1-4, index 5-8, middle 9-12,
// ring 13-16, little 17-20, every finger from the wrist (joint 0) out.
extern const std::array<std::array<int, 2>, 20> kBones;

struct HandResult {
  float score = 0;                                  // detector confidence in [0, 1]
  std::array<double, 4> box{};                      // x0, y0, x1, y1, original-image pixels
  std::array<std::array<double, 2>, kNumJoints> joints_2d{};   // original-image pixels
  std::array<std::array<double, 3>, kNumJoints> joints_rel{};  // unit scale, root-relative
  double scale = 0;                                 // metres (mean IMR bone length)
  std::array<double, 3> root_cam{};                 // metres, camera frame
  std::array<std::array<double, 3>, kNumJoints> joints_cam{};  // metres, camera frame
  bool degenerate = false;                                     // the metric solve gave no pose (SPEC §6)
  Degeneracy degenerate_reason = Degeneracy::none;             // why, when degenerate
};

// The metric solve's answer (degenerate, root_cam, joints_cam) into the hand.
void set_solution(HandResult& hand, const SolverOutput<double>& solution);

// How many of a solved hand's joints lie at z <= 0 (0 for a degenerate hand). SPEC §6 flags only
// t_z <= 0, but a visible hand has every joint in front of the camera: a count above 0 means the
// 2D and 3D layouts disagree and the depth is implausible.
int joints_behind_camera(const HandResult& hand);

// SPEC §1's JSON object for one hand; a degenerate hand's metric fields are null. Beside SPEC §1's
// fields, "joints_behind_camera" carries joints_behind_camera(hand), so that a reader of the JSON
// can drop implausible solves as `scalehp infer`'s table marks them.
nlohmann::json to_json(const HandResult& hand);

}  // namespace scalehp
