// `scalehp parity`: the whole pipeline on the Vulkan and the CPU backend, every
// stage tensor compared.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "command.h"
#include "error.h"
#include "file_bytes.h"
#include "golden.h"
#include "model_cli.h"
#include "vk_context.h"

namespace scalehp::cli {
namespace {

const char kHelp[] =
    "usage: scalehp parity --image IMG [--model FILE] [--K fx,fy,cx,cy | --K-json FILE] [--device D]\n"
    "                      [--bound R] [--box-threshold T] [--golden DIR]\n"
    "       scalehp parity --golden DIR [--device D] [--bound R]\n\n"
    "Runs the model on the Vulkan backend (every tensor kept) and on the CPU backend and prints,\n"
    "per named tensor along the pipeline, the max absolute difference and the max-norm relative\n"
    "difference max|vulkan - cpu| / max|cpu|. Bounds: R (default 1e-4) for float tensors, equality\n"
    "for the top-k and kept-hand indices, and 0.01 mm for the final camera-space joints. Exits 1\n"
    "when any is exceeded; a NaN on either side exceeds every bound, and the first tensor that\n"
    "holds one is named. Without intrinsics, fx = fy = the image's long edge at its centre. A lower\n"
    "--box-threshold keeps more hands, so that the hand decoder is compared too.\n\n"
    "The CPU backend runs first, and the Vulkan run takes its top-k tokens and kept hands, so that\n"
    "each stage is compared on the same inputs: near-tied scores that select differently would\n"
    "otherwise make every later tensor differ. What the Vulkan run would have selected itself is\n"
    "compared too (own_topk_indices, own_kept_indices: equality).\n\n"
    "--golden DIR adds, per tensor, each backend's max-norm relative difference from the Python\n"
    "reference's tensors in DIR (`ref.py golden --out DIR`; with --float64 they are a double-precision\n"
    "pass rounded to float32, which tells which backend is farther from the exact result). DIR's\n"
    "model.safetensors, image.png and intrinsics are the inputs, as its tensors are theirs: an\n"
    "--image, --K or --model that gives another is refused. Stages after a top-k or kept-hand\n"
    "selection that differs from the reference's are not compared with it (-); a tensor whose\n"
    "shape is not the reference's shows both shapes. The bounds and the exit status stay those of\n"
    "Vulkan against the CPU.\n";

struct Diff {
  double abs = 0, rel = 0;
  int64_t nan_a = 0, nan_b = 0;  // NaN elements on each side: never a match
};

Diff diff(const HostTensor& a, const HostTensor& b) {
  Diff d;
  if (a.numel() != b.numel()) return {INFINITY, INFINITY};
  double den = 0;
  for (int64_t i = 0; i < a.numel(); ++i) {
    const double x = a.dtype == DType::I32 ? a.i32()[i] : a.f32()[i];
    const double y = b.dtype == DType::I32 ? b.i32()[i] : b.f32()[i];
    d.nan_a += std::isnan(x);
    d.nan_b += std::isnan(y);
    if (std::isnan(x) || std::isnan(y)) continue;
    if (x != y && (std::isinf(x) || std::isinf(y))) d.abs = INFINITY;
    if (!std::isfinite(x)) continue;  // the same infinity on both sides (+inf proposals)
    d.abs = std::max(d.abs, std::abs(x - y));
    den = std::max(den, std::abs(x));
  }
  d.rel = den > 0 ? d.abs / den : d.abs;
  if (d.nan_a || d.nan_b) d.abs = d.rel = INFINITY;
  return d;
}

// The --golden columns: each backend against the reference's tensor, up to the
// first selection (top-k tokens, kept hands) that differs from the reference's,
// after which the two pipelines run on different inputs.
class GoldenColumns {
 public:
  explicit GoldenColumns(const GoldenDir* golden) : golden_(golden) {}

  std::string row(const std::string& name, const HostTensor& cpu, const HostTensor& vk) {
    char buf[96];
    if (!diverged_at_.empty()) return "  " + std::string(12, ' ') + "-" + std::string(14, ' ') + "-";
    const std::optional<HostTensor> want = golden_->stage(name);
    if (!want) return "  (not in the golden files)";
    if (cpu.dtype == DType::I32) {
      diverged_at_ = name;               // unless equal, below
      if (want->numel() != cpu.numel())  // "30 of 12 differ"
        return "  the reference's " + std::to_string(want->numel()) + ", the cpu's " +
               std::to_string(cpu.numel()) + ": later stages not compared";
      int64_t differ = 0;
      for (int64_t i = 0; i < cpu.numel(); ++i) differ += want->i32()[i] != cpu.i32()[i];
      if (differ == 0) {
        diverged_at_.clear();
        return "  equal";
      }
      return "  " + std::to_string(differ) + " of the reference's " + std::to_string(want->numel()) +
             " differ from the cpu's: later stages not compared";
    }
    if (want->numel() != cpu.numel()) {  // the summary's inf of the difference said nothing of why
      if (other_shape_.empty()) other_shape_ = name;
      ++other_shapes_;
      return "  the reference's is " + shape_str(want->shape) + ", the backends' " + shape_str(cpu.shape);
    }
    const bool rooted = name == "hand_j3d";  // the reference keeps j3d root-relative
    const double c = diff(*want, rooted ? root_relative(cpu) : cpu).rel;
    const double v = diff(*want, rooted ? root_relative(vk) : vk).rel;
    note(cpu_, c, name);
    note(vulkan_, v, name);
    std::snprintf(buf, sizeof buf, "  %10.3e  %13.3e", c, v);
    return buf;
  }

  void summary() const {
    std::printf("golden (%s, %s): largest relative difference cpu %.3e (%s), vulkan %.3e (%s)\n",
                golden_->dir().c_str(), golden_->precision().c_str(), cpu_.rel, cpu_.name.c_str(),
                vulkan_.rel, vulkan_.name.c_str());
    if (other_shapes_)
      std::printf("golden: %d tensor%s of another shape than the reference's, not compared (%s first)\n",
                  other_shapes_, other_shapes_ == 1 ? "" : "s", other_shape_.c_str());
    if (!diverged_at_.empty())
      std::printf(
          "golden: %s differs from the reference's, so the stages after it were not compared with it\n",
          diverged_at_.c_str());
  }

 private:
  struct Worst {
    double rel = 0;
    std::string name = "-";
  };
  static void note(Worst& w, double rel, const std::string& name) {
    if (!(rel <= w.rel)) w = {rel, name};  // a NaN is the worst
  }
  const GoldenDir* golden_;
  std::string diverged_at_, other_shape_;
  int other_shapes_ = 0;
  Worst cpu_, vulkan_;
};

// The first field of `want` that `got` does not have alike, as "backbone.depths [1,1,1,1], not
// [1,1,2,1]" (objects entered, other values compared whole), or "" where every field agrees.
std::string first_difference(const nlohmann::json& got, const nlohmann::json& want,
                             const std::string& at = "") {
  if (want.is_object() && got.is_object()) {
    for (const auto& [key, value] : want.items()) {
      const std::string where = at.empty() ? key : at + "." + key;
      if (!got.contains(key)) return where + " absent, not " + value.dump();
      if (std::string d = first_difference(got[key], value, where); !d.empty()) return d;
    }
    for (const auto& [key, value] : got.items())
      if (!want.contains(key))
        return (at.empty() ? key : at + "." + key) + " " + value.dump() + ", not absent";
    return "";
  }
  return got == want ? "" : at + " " + got.dump() + ", not " + want.dump();
}

// The golden tensors are of DIR's image, K and model: another --image, --K or --model
// compared both backends with the tensors of another input, every row a large difference
// (or inf where a shape differed) and no word of why. The same input, named again, is
// taken.
void check_golden_inputs(const ParsedArgs& a, const GoldenDir& golden, const RgbImage& img,
                         const Intrinsics<double>& K, const Model& model) {
  const std::string tail = " that --golden " + golden.dir() + " holds: its tensors are of that one (leave ";
  if (a.has("--image")) {
    const RgbImage own = load_image(golden.image_path());
    if (img.width != own.width || img.height != own.height || img.rgb != own.rgb)
      throw InputError("--image " + a.get("--image") + " is another image than the " + golden.image_path() +
                       tail + "--image out)");
  }
  const Intrinsics<double>& g = golden.K();
  auto near = [](double x, double y) { return std::abs(x - y) <= 1e-9 * std::max(std::abs(x), std::abs(y)); };
  if (!(near(K.fx, g.fx) && near(K.fy, g.fy) && near(K.cx, g.cx) && near(K.cy, g.cy)))
    throw InputError(std::string(a.has("--K") ? "--K" : "--K-json") + " gives other intrinsics than the K" +
                     tail + (a.has("--K") ? "--K" : "--K-json") + " out)");
  if (a.has("--model")) {
    if (a.get("--model") == "-")
      throw InputError("--model - with --golden: the golden tensors are of " + golden.model_path() +
                       " (leave --model out)");
    const FileView given = map_file_bytes(a.get("--model"), "model file");
    const FileView own = map_file_bytes(golden.model_path(), "model file");
    if (given.size != own.size ||
        (given.size && std::memcmp(given.data.get(), own.data.get(), given.size) != 0))
      throw InputError("--model " + a.get("--model") + " is another model than the " + golden.model_path() +
                       tail + "--model out)");
  }
  // DIR's own model file replaced by another (a copy of the bundled model): every row compared
  // tensors of two architectures, "the reference's is [183,96]", a summary of inf and exit 0.
  // (The model's text parses: the model was built from it.)
  if (const std::string first = first_difference(nlohmann::json::parse(model.config_text()), golden.config());
      !first.empty()) {
    throw InputError(
        model.label() + ": its configuration is not the one " + golden.dir() + "/golden.json records (" +
        terminal_text(first.substr(0, 200)) +
        "): the golden tensors are another model's (`ref.py golden --model FILE --out DIR` writes them "
        "for this one)");
  }
}

int run_parity(const std::vector<std::string>& args) {
  if (wants_help(args)) {
    std::fputs(kHelp, stdout);
    return 0;
  }
  const ParsedArgs a = parse_args(
      args, {"--model", "--image", "--K", "--K-json", "--device", "--bound", "--box-threshold", "--golden"},
      {}, "parity");
  std::optional<GoldenDir> golden;
  if (a.has("--golden")) golden.emplace(a.get("--golden"));
  if (!a.has("--image") && !golden)
    throw InputError("needs --image IMG or --golden DIR (see scalehp parity --help)");
  const double bound = a.has("--bound") ? parse_number("--bound", a.get("--bound")) : 1e-4;
  if (!(bound > 0)) throw InputError("--bound must be a positive number");
  check_one_stdin(a.get("--image") == "-", "--image -", a.get("--model") == "-", "--model -");
  const RgbImage img = load_image(a.has("--image") ? stdin_path(a.get("--image"), "--image -", "image")
                                                   : golden->image_path());
  const bool own_K = a.has("--K") || a.has("--K-json") || !golden;
  const Intrinsics<double> K = own_K ? one_image_K(a, img.width, img.height) : golden->K();
  std::shared_ptr<Model> model =
      open_model(a.has("--model") || !golden ? a.get("--model") : golden->model_path());
  if (golden) check_golden_inputs(a, *golden, img, K, *model);
  // The engine's advice where there is no device, to run on the CPU backend, is not
  // parity's: it compares the two backends.
  std::vector<DeviceInfo> devices;
  std::string failure;
  try {
    devices = list_devices();
  } catch (const std::exception& e) {
    failure = std::string(" (") + e.what() + ")";
  }
  if (devices.empty())
    throw InputError("no Vulkan device" + failure +
                     ": parity compares the Vulkan backend's tensors with the CPU backend's, and needs one");
  EngineOptions vo;
  vo.backend = "vulkan";
  vo.device = a.get("--device");
  vo.keep_all = true;
  vo.check_finite = false;  // compare every tensor, NaN included, on both backends
  vo.box_threshold = a.has("--box-threshold") ? parse_score("--box-threshold", a.get("--box-threshold")) : -1;
  EngineOptions co = vo;
  co.backend = "cpu";
  auto vk = make_engine(model, vo);
  auto cpu = make_engine(model, co);
  const std::vector<HandResult> hc = cpu->run(img, K);
  auto indices = [](const HostTensor& t) { return std::vector<int>(t.i32(), t.i32() + t.numel()); };
  Engine::Selections picked{indices(cpu->tensor("topk_indices")), indices(cpu->tensor("kept_indices"))};
  const std::vector<HandResult> hv = vk->run_with_selections(img, K, picked);
  bool ok = true;
  std::string first_nan;  // the first tensor along the pipeline with a NaN on either side
  GoldenColumns gold(golden ? &*golden : nullptr);
  std::printf("%-28s %-14s %12s %12s  %-14s%s\n", "tensor", "shape", "max abs", "max rel", "bound",
              golden ? "  cpu-golden  vulkan-golden" : "");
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
    const std::string verdict = std::string(exact ? "equal " : "rel ") + (pass ? "ok" : "EXCEEDED");
    std::printf("%-28s %-14s %12.3e %12.3e  %-14s", name.c_str(), shape_str(c.shape).c_str(), d.abs, d.rel,
                verdict.c_str());
    if (golden) std::printf("%s", gold.row(name, c, v).c_str());
    if (d.nan_a || d.nan_b) {
      std::printf("  NaN: %lld on cpu, %lld on vulkan", (long long)d.nan_a, (long long)d.nan_b);
      if (first_nan.empty()) first_nan = name;
    }
    std::printf("\n");
  }
  // What the Vulkan run would have chosen from its own scores.
  for (const auto& [own, used] : {std::pair<const char*, const char*>{"own_topk_indices", "topk_indices"},
                                  {"own_kept_indices", "kept_indices"}}) {
    const std::vector<int> mine = indices(vk->tensor(own)), theirs = indices(cpu->tensor(used));
    size_t differ = 0;  // positions that differ; every one when the counts do
    if (mine.size() != theirs.size())
      differ = std::max(mine.size(), theirs.size());
    else
      for (size_t i = 0; i < mine.size(); ++i) differ += mine[i] != theirs[i];
    ok = ok && differ == 0;
    std::printf("%-28s %-14s %12zu %12s  equal %s", (std::string("vulkan ") + own).c_str(),
                ("[" + std::to_string(mine.size()) + "]").c_str(), differ, "", differ ? "EXCEEDED" : "ok");
    if (differ)
      std::printf("  (%zu of %zu differ from the cpu's; later stages compared on the cpu's)", differ,
                  theirs.size());
    std::printf("\n");
  }
  double worst_mm = 0;
  if (hv.size() != hc.size()) {
    std::printf("hands: %zu on vulkan, %zu on cpu\n", hv.size(), hc.size());
    ok = false;
  } else {
    for (size_t k = 0; k < hc.size(); ++k)
      for (int j = 0; j < kNumJoints; ++j)
        for (int x = 0; x < 3; ++x) {
          const double e =
              1e3 * std::abs(hv[k].joints_cam[size_t(j)][size_t(x)] - hc[k].joints_cam[size_t(j)][size_t(x)]);
          worst_mm = std::max(worst_mm, std::isnan(e) ? INFINITY : e);  // NaN is never a match
        }
    const bool pass = worst_mm <= 0.01;
    ok = ok && pass;
    std::printf("%-28s %-14s %12.3e %12s  mm %s\n", "joints_cam (mm)", ("[" + std::to_string(hc.size()) + ",21,3]").c_str(),
                worst_mm, "", pass ? "ok" : "EXCEEDED");
  }
  if (!first_nan.empty())
    std::printf("NaN from %s on: the model's arithmetic overflows float32 there, or a backend is wrong\n",
                first_nan.c_str());
  if (golden) gold.summary();
  std::printf("%s\n", ok ? "parity: ok" : "parity: bounds exceeded");
  return ok ? 0 : 1;
}

}  // namespace
}  // namespace scalehp::cli

SCALEHP_COMMAND(parity, "parity --image IMG [--model FILE] | parity --golden DIR",
                "every pipeline tensor on Vulkan against the CPU backend (and the Python reference's)",
                scalehp::cli::run_parity);
