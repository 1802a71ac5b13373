// `scalehp parity`: the whole pipeline on the Vulkan and the CPU backend, every
// stage tensor compared.
#include <cmath>
#include <cstdio>
#include <cstdlib>

#include "command.h"
#include "error.h"
#include "model_cli.h"

namespace scalehp::cli {
namespace {

const char kHelp[] =
    "usage: scalehp parity --image IMG [--model FILE] [--K fx,fy,cx,cy] [--device D] [--bound R]\n"
    "                      [--box-threshold T]\n\n"
    "Runs the model on the Vulkan backend (every tensor kept) and on the CPU backend and prints,\n"
    "per named tensor along the pipeline, the max absolute difference and the max-norm relative\n"
    "difference max|vulkan - cpu| / max|cpu|. Bounds: R (default 1e-4) for float tensors, equality\n"
    "for the top-k and kept-hand indices, and 0.01 mm for the final camera-space joints. Exits 1\n"
    "when any is exceeded. Without --K, fx = fy = the image's long edge at its centre. A lower\n"
    "--box-threshold keeps more hands, so that the hand decoder is compared too.\n";

struct Diff {
  double abs = 0, rel = 0;
};

Diff diff(const HostTensor& a, const HostTensor& b) {
  Diff d;
  if (a.numel() != b.numel()) return {INFINITY, INFINITY};
  double den = 0;
  for (int64_t i = 0; i < a.numel(); ++i) {
    const double x = a.dtype == DType::I32 ? a.i32()[i] : a.f32()[i];
    const double y = b.dtype == DType::I32 ? b.i32()[i] : b.f32()[i];
    if (std::isfinite(x) != std::isfinite(y)) return {INFINITY, INFINITY};
    if (!std::isfinite(x)) continue;  // +inf proposals on both sides
    d.abs = std::max(d.abs, std::abs(x - y));
    den = std::max(den, std::abs(x));
  }
  d.rel = den > 0 ? d.abs / den : d.abs;
  return d;
}

int run_parity(const std::vector<std::string>& args) {
  if (!args.empty() && (args[0] == "--help" || args[0] == "-h")) {
    std::fputs(kHelp, stdout);
    return 0;
  }
  const ParsedArgs a = parse_args(args, {"--model", "--image", "--K", "--device", "--bound", "--box-threshold"}, {}, "parity");
  if (!a.has("--image")) throw InputError("needs --image IMG (see scalehp parity --help)");
  const double bound = a.has("--bound") ? parse_number("--bound", a.get("--bound")) : 1e-4;
  if (!(bound > 0)) throw InputError("--bound must be a positive number");
  const RgbImage img = load_image(a.get("--image"));
  const int L = std::max(img.width, img.height);
  const Intrinsics<double> K =
      a.has("--K") ? parse_K(a.get("--K")) : Intrinsics<double>{double(L), double(L), (img.width - 1) / 2.0,
                                                                (img.height - 1) / 2.0};
  std::shared_ptr<Model> model = open_model(a.get("--model"));
  EngineOptions vo;
  vo.backend = "vulkan";
  vo.device = a.get("--device");
  vo.keep_all = true;
  vo.box_threshold = a.has("--box-threshold") ? parse_score("--box-threshold", a.get("--box-threshold")) : -1;
  EngineOptions co = vo;
  co.backend = "cpu";
  auto vk = make_engine(model, vo);
  auto cpu = make_engine(model, co);
  const std::vector<HandResult> hv = vk->run(img, K), hc = cpu->run(img, K);
  bool ok = true;
  std::printf("%-28s %-14s %12s %12s  %s\n", "tensor", "shape", "max abs", "max rel", "bound");
  for (const std::string& name : cpu->stage_tensor_names()) {
    if (!vk->has_tensor(name)) {
      std::printf("%-28s missing on vulkan\n", name.c_str());
      ok = false;
      continue;
    }
    const HostTensor c = cpu->tensor(name), v = vk->tensor(name);
    const Diff d = diff(c, v);
    const bool exact = c.dtype == DType::I32;
    const bool pass = exact ? d.abs == 0 : d.rel <= bound;
    ok = ok && pass;
    std::printf("%-28s %-14s %12.3e %12.3e  %s %s\n", name.c_str(), shape_str(c.shape).c_str(), d.abs, d.rel,
                exact ? "equal" : "rel", pass ? "ok" : "EXCEEDED");
  }
  double worst_mm = 0;
  if (hv.size() != hc.size()) {
    std::printf("hands: %zu on vulkan, %zu on cpu\n", hv.size(), hc.size());
    ok = false;
  } else {
    for (size_t k = 0; k < hc.size(); ++k)
      for (int j = 0; j < kNumJoints; ++j)
        for (int x = 0; x < 3; ++x)
          worst_mm = std::max(worst_mm, 1e3 * std::abs(hv[k].joints_cam[size_t(j)][size_t(x)] -
                                                       hc[k].joints_cam[size_t(j)][size_t(x)]));
    const bool pass = worst_mm <= 0.01;
    ok = ok && pass;
    std::printf("%-28s %-14s %12.3e %12s  mm %s\n", "joints_cam (mm)", ("[" + std::to_string(hc.size()) + ",21,3]").c_str(),
                worst_mm, "", pass ? "ok" : "EXCEEDED");
  }
  std::printf("%s\n", ok ? "parity: ok" : "parity: bounds exceeded");
  return ok ? 0 : 1;
}

}  // namespace
}  // namespace scalehp::cli

SCALEHP_COMMAND(parity, "parity --image IMG [--model FILE]",
                "every pipeline tensor on Vulkan against the CPU backend", scalehp::cli::run_parity);
