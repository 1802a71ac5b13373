#include "hand_result.h"

#include <nlohmann/json.hpp>

namespace scalehp {

const std::array<std::array<int, 2>, 20> kBones = {{{0, 1}, {1, 2}, {2, 3}, {3, 4},
                                                    {0, 5}, {5, 6}, {6, 7}, {7, 8},
                                                    {0, 9}, {9, 10}, {10, 11}, {11, 12},
                                                    {0, 13}, {13, 14}, {14, 15}, {15, 16},
                                                    {0, 17}, {17, 18}, {18, 19}, {19, 20}}};

void set_solution(HandResult& h, const SolverOutput<double>& o) {
  h.degenerate = o.degenerate;
  h.degenerate_reason = o.reason;
  for (int a = 0; a < 3; ++a) h.root_cam[size_t(a)] = o.root_cam[a];
  for (int j = 0; j < kNumJoints; ++j)
    for (int a = 0; a < 3; ++a) h.joints_cam[size_t(j)][size_t(a)] = o.joints_cam(j, a);
}

int joints_behind_camera(const HandResult& h) {
  if (h.degenerate) return 0;
  int n = 0;
  for (const auto& q : h.joints_cam) n += q[2] <= 0.0 ? 1 : 0;
  return n;
}

nlohmann::json to_json(const HandResult& h) {
  nlohmann::json j;
  j["score"] = h.score;
  j["box"] = h.box;
  j["joints_2d"] = h.joints_2d;
  j["joints_rel"] = h.joints_rel;
  j["scale"] = h.scale;
  j["degenerate"] = h.degenerate;
  j["joints_behind_camera"] = joints_behind_camera(h);
  if (h.degenerate) {
    j["root_cam"] = nullptr;
    j["joints_cam"] = nullptr;
  } else {
    j["root_cam"] = h.root_cam;
    j["joints_cam"] = h.joints_cam;
  }
  return j;
}

}  // namespace scalehp
