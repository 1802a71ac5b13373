// The README's embedding example as a program: `hands MODEL IMAGE K.json BACKEND` prints
// the backend, then one line per hand (score, root in mm), then "N hands"; then it checks
// solve_hands on the same hands.
#include <scalehp/scalehp.h>

#include <cmath>
#include <cstdio>
#include <fstream>
#include <nlohmann/json.hpp>

int main(int argc, char** argv) {
  if (argc != 5) {
    std::fprintf(stderr, "usage: hands MODEL IMAGE K.json BACKEND\n");
    return 2;
  }
  try {
    const nlohmann::json K = nlohmann::json::parse(std::ifstream(argv[3]));
    auto model = scalehp::Model::load(argv[1]);
    scalehp::Engine engine(model, {argv[4]});
    std::printf("%s\n", engine.description().c_str());
    const scalehp::RgbImage image = scalehp::load_image(argv[2]);
    const std::vector<scalehp::HandResult> hands = engine.run(
        image, {K[0][0].get<double>(), K[1][1].get<double>(), K[0][2].get<double>(), K[1][2].get<double>()});
    for (const scalehp::HandResult& h : hands)
      std::printf("hand %.3f root %.1f %.1f %.1f mm%s\n", h.score, h.root_cam[0] * 1e3, h.root_cam[1] * 1e3,
                  h.root_cam[2] * 1e3,
                  h.degenerate || scalehp::joints_behind_camera(h) ? " (degenerate)" : "");
    std::printf("%zu hands\n", hands.size());
    // The solver's types hold fixed-size Eigen matrices, and this program is compiled without
    // the library's -march=native: solve the hands again through the library's solve_hands
    // (a std::vector of them), and the roots must be the engine's.
    std::vector<scalehp::SolverInput<double>> inputs(hands.size());
    for (size_t i = 0; i < hands.size(); ++i) {
      for (int j = 0; j < scalehp::kNumJoints; ++j)
        for (int c = 0; c < 3; ++c) {
          if (c < 2) inputs[i].joints_2d(j, c) = hands[i].joints_2d[j][c];
          inputs[i].joints_rel(j, c) = hands[i].joints_rel[j][c];
        }
      inputs[i].scale = hands[i].scale;
    }
    const auto solved = scalehp::solve_hands<double>(
        {K[0][0].get<double>(), K[1][1].get<double>(), K[0][2].get<double>(), K[1][2].get<double>()}, inputs);
    for (size_t i = 0; i < hands.size(); ++i)
      for (int c = 0; c < 3; ++c)
        if (std::abs(solved.at(i).root_cam[c] - hands[i].root_cam[c]) > 1e-9) {
          std::fprintf(stderr, "hands: hand %zu: solve_hands gives root[%d] = %g, the engine %g\n", i, c,
                       solved[i].root_cam[c], hands[i].root_cam[c]);
          return 1;
        }
    std::printf("solve_hands agrees\n");
  } catch (const scalehp::InputError& e) {  // bad input: a file, the intrinsics (scalehp.h declares it)
    std::fprintf(stderr, "hands: %s\n", e.what());
    return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "hands: %s\n", e.what());
    return 1;
  }
  return 0;
}
