// `scalehp solve FILE.json`: the metric solver of SPEC §6 on hands given as JSON.
//
// In:  {"K": [[fx,0,cx],[0,fy,cy],[0,0,1]],
//       "hands": [{"joints_2d": 21x2, "joints_rel": 21x3, "scale": s, "weights": 21 (optional)}, ...]}
// A key the file holds that is neither solve's nor one `scalehp infer --json` writes is refused:
// a misspelt optional key ("weight") would otherwise be passed over, the hand solved unweighted.
// Out: {"hands": [{"t_norm": [3], "root_cam": [3], "joints_cam": 21x3, "degenerate": bool,
//                  "degenerate_reason": "..." (only when degenerate)}, ...]}
#include <algorithm>
#include <cstdio>
#include <initializer_list>
#include <string>
#include <vector>

#include "command.h"
#include "error.h"
#include "hand_json.h"
#include "solver.h"

namespace scalehp::cli {
namespace {

const char kSolveHelp[] =
    "usage: scalehp solve FILE.json\n\n"
    "Least-squares metric translation (SPEC section 6) for every hand of FILE.json:\n"
    "  {\"K\": [[fx,0,cx],[0,fy,cy],[0,0,1]],\n"
    "   \"hands\": [{\"joints_2d\": 21x2 px, \"joints_rel\": 21x3 unit scale, \"scale\": metres,\n"
    "              \"weights\": 21 numbers >= 0 (optional)}, ...]}\n"
    "The JSON of one image from scalehp infer --json, with \"K\" added, is such a file: the\n"
    "other keys infer writes are ignored, and any key neither writes is refused.\n"
    "Prints {\"hands\": [{\"t_norm\", \"root_cam\", \"joints_cam\", \"degenerate\"}, ...]} on stdout;\n"
    "a degenerate hand's outputs are zeros and \"degenerate_reason\" names why (docs/SOLVER.md).\n";

// Refuses a key of `object` that is not in `read` (what solve reads) or `ignored` (what infer
// writes there besides).
void check_keys(const nlohmann::json& object, std::initializer_list<const char*> read,
                std::initializer_list<const char*> ignored, const std::string& file,
                const std::string& where) {
  const auto in = [](std::initializer_list<const char*> keys, const std::string& key) {
    return std::find(keys.begin(), keys.end(), key) != keys.end();
  };
  for (const auto& item : object.items()) {
    if (in(read, item.key()) || in(ignored, item.key())) continue;
    std::string names;
    for (std::size_t i = 0; i < read.size(); ++i)
      names += std::string(i == 0                 ? ""
                           : i + 1 == read.size() ? " and "
                                                  : ", ") +
               "\"" + read.begin()[i] + "\"";
    throw InputError(file + ": " + where + "unknown key \"" + item.key() + "\" (solve reads " + names +
                     " there, and ignores the other keys scalehp infer --json writes)");
  }
}

SolverInput<double> read_hand(const nlohmann::json& h, const std::string& file, const std::string& where) {
  if (!h.is_object()) throw InputError(file + ": " + where + ": expected an object, got " + h.type_name());
  check_keys(h, {"joints_2d", "joints_rel", "scale", "weights"},
             {"score", "box", "degenerate", "joints_behind_camera", "root_cam", "joints_cam"}, file,
             where + ": ");
  for (const char* key : {"joints_2d", "joints_rel", "scale"})
    if (!h.contains(key)) throw InputError(file + ": " + where + ": missing \"" + key + "\"");
  SolverInput<double> in;
  in.joints_2d = json_io::joints2(h["joints_2d"], file, where + ".joints_2d");
  in.joints_rel = json_io::joints3(h["joints_rel"], file, where + ".joints_rel");
  in.scale = json_io::number(h["scale"], file, where + ".scale");
  if (h.contains("weights") && !h["weights"].is_null()) {
    in.weights = JointWeights<double>(json_io::vector(h["weights"], kNumJoints, file, where + ".weights"));
  }
  return in;
}

nlohmann::json rows(const Eigen::Ref<const Eigen::MatrixXd>& m) {
  nlohmann::json out = nlohmann::json::array();
  for (Eigen::Index r = 0; r < m.rows(); ++r) {
    nlohmann::json row = nlohmann::json::array();
    for (Eigen::Index c = 0; c < m.cols(); ++c) row.push_back(m(r, c));
    out.push_back(row);
  }
  return out;
}

int run_solve(const std::vector<std::string>& args) {
  if (wants_help(args)) {
    std::fputs(kSolveHelp, stdout);
    return 0;
  }
  if (args.size() != 1) throw InputError("expected one argument FILE.json (see scalehp solve --help)");
  const std::string& file = args[0];
  if (file.empty())
    throw InputError("an empty argument where FILE.json was expected (see scalehp solve --help)");
  const nlohmann::json doc = json_io::load_file(file);
  if (!doc.is_object()) throw InputError(file + ": expected an object with \"K\" and \"hands\"");
  if (!doc.contains("K")) throw InputError(file + ": missing \"K\"");
  if (!doc.contains("hands") || !doc["hands"].is_array())
    throw InputError(file + ": missing \"hands\" (a list)");
  check_keys(doc, {"K", "hands"}, {"image", "width", "height"}, file, "");
  const Intrinsics<double> K = json_io::intrinsics(doc["K"], file, "K");

  std::vector<SolverInput<double>> hands;
  for (std::size_t i = 0; i < doc["hands"].size(); ++i)
    hands.push_back(read_hand(doc["hands"][i], file, "hands[" + std::to_string(i) + "]"));

  nlohmann::json out_hands = nlohmann::json::array();
  for (const SolverOutput<double>& s : solve_hands(K, hands)) {
    nlohmann::json h;
    h["t_norm"] = {s.t_norm(0), s.t_norm(1), s.t_norm(2)};
    h["root_cam"] = {s.root_cam(0), s.root_cam(1), s.root_cam(2)};
    h["joints_cam"] = rows(s.joints_cam);
    h["degenerate"] = s.degenerate;
    if (s.degenerate) h["degenerate_reason"] = degeneracy_name(s.reason);
    out_hands.push_back(h);
  }
  std::printf("%s\n", json_io::text({{"hands", out_hands}}).c_str());
  return 0;
}

}  // namespace
}  // namespace scalehp::cli

SCALEHP_COMMAND(solve, "solve FILE.json", "least-squares metric translation of 2D+3D hands (JSON out)",
                scalehp::cli::run_solve);
