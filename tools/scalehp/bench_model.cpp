// `scalehp bench --model FILE --image IMG`: the whole pipeline per stage on the
// CPU backend and on Vulkan, and the PyTorch reference on the same image and
// thread count in the same run (tools/python/ref_timing.py), so that the
// ratios come from one machine state. First (cold) runs are reported apart.
#include <sched.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cstdio>
#include <nlohmann/json.hpp>
#include <thread>

#include "command.h"
#include "error.h"
#include "file_bytes.h"
#include "hand_json.h"
#include "image.h"
#include "model_cli.h"
#include "vk_context.h"

namespace scalehp::cli {
namespace {

// CPUs this process may run on (taskset/cgroups), the thread count the
// reference gets so that both use the same cores.
unsigned usable_cpus() {
  cpu_set_t set;
  if (sched_getaffinity(0, sizeof set, &set) == 0) return std::max(1, CPU_COUNT(&set));
  return std::max(1u, std::thread::hardware_concurrency());
}

const char kHelp[] =
    "usage: scalehp bench --image IMG [--model FILE] [--K fx,fy,cx,cy | --K-json FILE] [--reps N]\n"
    "                     [--backends cpu,vulkan,torch] [--box-threshold T] [--profile N] [--json]\n\n"
    "Median latency per stage (preprocess, backbone, encoder, query selection, decoder, filter,\n"
    "hand decoder, solver) of the whole pipeline on the CPU backend, on Vulkan and for the\n"
    "PyTorch reference (same image, same thread count), first runs apart; peak device memory\n"
    "against the weights plus 1.5x the largest stage's activations, and each stage's dispatches.\n"
    "Decoding the image file to RGB is timed apart (the pipeline starts from RGB), against the\n"
    "reference's decode_rgb.\n"
    "The Vulkan times are those of an engine without timestamp queries, the latency `infer`\n"
    "has; its backbone/encoder split is the share measured by a second engine with a query\n"
    "after every dispatch, run alternately (its slower total is printed too). --profile N lists\n"
    "the N costliest nodes, each node of every layer as one line: on Vulkan by those timestamps,\n"
    "on the CPU backend by each node's time in the timed runs. --reps N: the timed runs after the\n"
    "first (1 to 100000, default 5).\n";

const std::vector<std::string> kStages = {"preprocess", "backbone", "encoder", "query_selection", "decoder",
                                          "filter", "hand_decoder", "solver", "total"};

std::map<std::string, double> stages(const StageTimes& t) {
  return {{"preprocess", t.preprocess},     {"backbone", t.backbone},   {"encoder", t.encoder_graph - t.backbone},
          {"query_selection", t.query_selection}, {"decoder", t.decoder}, {"filter", t.filter},
          {"hand_decoder", t.hand_decoder}, {"solver", t.solver},       {"total", t.total()}};
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? 0 : v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]);
}

struct Result {
  std::string name;
  std::map<std::string, double> first, med;
  size_t hands = 0;
  double decode_ms = -1;  // the image file to RGB, median; apart from the stages
  nlohmann::json extra;
};

// A node label with its layer and level numbers as '*', so that the same
// node of every layer is one line of the profile.
std::string label_pattern(const std::string& label) {
  std::string out, part;
  auto flush = [&] {
    const bool number = !part.empty() && std::all_of(part.begin(), part.end(), ::isdigit);
    out += number ? "*" : part;
    part.clear();
  };
  for (char ch : label) {
    if (ch == '.') {
      flush();
      out += '.';
    } else {
      part += ch;
    }
  }
  flush();
  return out;
}

// Per node pattern, its dispatches' or nodes' summed milliseconds in each run.
// Each run is folded in as it comes: keeping every run's node list would grow
// the heap between runs, and the CPU backend's next allocations would then
// land on fresh pages (its first node read 1.8 ms instead of 0.2).
class Profile {
 public:
  void add(const std::vector<Engine::NodeTime>& run) {
    for (auto& [key, row] : rows_) row.ms.push_back(0.0);
    for (const Engine::NodeTime& d : run) {
      Row& row = rows_[{d.stage, label_pattern(d.label)}];
      if (row.ms.size() < runs_ + 1) row.ms.resize(runs_ + 1, 0.0);
      row.ms.back() += d.ms;
      if (runs_ == 0) ++row.count;
    }
    ++runs_;
  }
  // The `top` costliest patterns by their median over the runs.
  nlohmann::json top(int top) const {
    std::vector<std::pair<double, nlohmann::json>> rows;
    for (const auto& [key, row] : rows_)
      rows.push_back({median(row.ms),
                      {{"stage", key.first}, {"node", key.second}, {"dispatches", row.count}, {"ms", median(row.ms)}}});
    std::stable_sort(rows.begin(), rows.end(), [](const auto& a, const auto& b) { return a.first > b.first; });
    nlohmann::json out = nlohmann::json::array();
    for (size_t i = 0; i < rows.size() && int(i) < top; ++i) out.push_back(rows[i].second);
    return out;
  }

 private:
  struct Row {
    std::vector<double> ms;
    int count = 0;
  };
  std::map<std::pair<std::string, std::string>, Row> rows_;  // (stage, pattern)
  size_t runs_ = 0;
};

Result bench_engine(std::shared_ptr<Model> model, const std::string& backend, const RgbImage& img,
                    const Intrinsics<double>& K, int reps, double box_threshold, int profile) {
  EngineOptions o;
  o.backend = backend;
  o.box_threshold = box_threshold;
  auto e = make_engine(model, o);
  // On Vulkan, the backbone's share of the encoder graph is known only from a
  // timestamp query after every dispatch, which costs lavapipe 10-40 us each
  // (docs/DECISIONS.md): timed that way, the pipeline is 15-20% slower than an
  // `infer` runs it. So the times are those of an engine without queries, and
  // a second engine with them, run alternately, gives the split.
  std::unique_ptr<Engine> split;
  if (e->on_vulkan()) {
    EngineOptions ts = o;
    ts.timestamps = true;
    split = make_engine(model, ts, /*quiet=*/true);
  }
  Result r;
  r.name = backend == "vulkan" ? "vulkan" : "cpu";
  r.hands = e->run(img, K).size();
  r.first = stages(e->times());
  if (split) split->run(img, K);
  std::map<std::string, std::vector<double>> all;
  std::vector<double> share, split_total;
  Profile timed;
  for (int i = 0; i < reps; ++i) {
    e->run(img, K);
    for (const auto& [k, v] : stages(e->times())) all[k].push_back(v);
    if (!split) {  // the CPU backend times every node as it runs
      if (profile > 0) timed.add(e->node_times());
      continue;
    }
    split->run(img, K);
    const StageTimes& t = split->times();
    share.push_back(t.encoder_graph > 0 ? t.backbone / t.encoder_graph : 0);
    split_total.push_back(t.total());
    if (profile > 0) timed.add(split->node_times());
  }
  for (const auto& [k, v] : all) r.med[k] = median(v);
  if (profile > 0) r.extra["profile"] = timed.top(profile);
  if (split) {
    // Without queries the backbone reads 0 and "encoder" is the whole encoder graph.
    const double f = median(share);
    for (auto* m : {&r.med, &r.first}) {
      const double graph = (*m)["encoder"] + (*m)["backbone"];
      (*m)["backbone"] = f * graph;
      (*m)["encoder"] = (1 - f) * graph;
    }
    r.extra["backbone_share_of_encoder_graph"] = f;
    r.extra["total_ms_with_timestamps"] = median(split_total);
  }
  if (!e->on_vulkan()) {
    nlohmann::json held = nlohmann::json::object(), without = nlohmann::json::object();
    for (const auto& [stage, bytes] : e->cpu_activation_bytes())
      held[stage] = bytes.first, without[stage] = bytes.second;
    r.extra["cpu_activation_bytes"] = held;
    r.extra["cpu_activation_bytes_without_reuse"] = without;
  }
  if (e->on_vulkan()) {
    r.extra["device"] = e->context()->info().name;
    r.extra["weights_bytes"] = e->device_weight_bytes();
    r.extra["model_weight_bytes"] = model->weight_bytes();
    r.extra["activation_bytes"] = e->device_activation_bytes();
    r.extra["input_bytes"] = e->device_input_bytes();
    r.extra["largest_stage_activation_bytes"] = e->largest_stage_activation_bytes();
    nlohmann::json per_stage = nlohmann::json::object();
    for (const auto& [stage, bytes] : e->stage_activation_bytes()) per_stage[stage] = bytes;
    r.extra["stage_activation_bytes"] = per_stage;
    nlohmann::json dispatches = nlohmann::json::object();
    for (const auto& [stage, n] : e->stage_dispatches()) dispatches[stage] = n;
    r.extra["stage_dispatches"] = dispatches;
    // Peak device memory of weights and activations (all arenas are alive at
    // once); the graph inputs' arenas are reported beside it.
    const uint64_t peak = e->device_weight_bytes() + e->device_activation_bytes();
    const double bound = double(model->weight_bytes()) + 1.5 * double(e->largest_stage_activation_bytes());
    r.extra["peak_bytes"] = peak;
    r.extra["bound_bytes"] = bound;
    r.extra["memory_within_bound"] = double(peak) <= bound;
  }
  return r;
}

Result bench_torch(const std::string& model, const std::string& image, const Intrinsics<double>& K, int reps,
                   double box_threshold) {
  char k[160];
  std::snprintf(k, sizeof k, "%.17g,%.17g,%.17g,%.17g", K.fx, K.fy, K.cx, K.cy);
  // Single-quoted for the shell, a quote inside as '\'' (a path with one broke the command).
  auto quoted = [](const std::string& s) {
    std::string q = "'";
    for (char c : s) q += c == '\'' ? std::string("'\\''") : std::string(1, c);
    return q + "'";
  };
  std::string cmd = "/usr/bin/python3 " +
                    quoted(std::string(SCALEHP_SOURCE_DIR) + "/tools/python/ref_timing.py") + " --model " +
                    quoted(model) + " --image " + quoted(image) + " --K " + k + " --reps " +
                    std::to_string(reps) + " --threads " + std::to_string(usable_cpus());
  if (box_threshold >= 0) cmd += " --box-threshold " + std::to_string(box_threshold);
  std::FILE* p = popen(cmd.c_str(), "r");
  if (!p) throw Error("cannot run the PyTorch reference: " + cmd);
  std::string out;
  std::array<char, 4096> buf;
  while (size_t n = std::fread(buf.data(), 1, buf.size(), p)) out.append(buf.data(), n);
  if (pclose(p) != 0) throw Error("the PyTorch reference failed: " + cmd);
  const nlohmann::json j = nlohmann::json::parse(out);
  Result r;
  r.name = "torch";
  r.hands = j["hands"].get<size_t>();
  auto conv = [](const nlohmann::json& m) {
    // The reference's detector is one forward: reported under "encoder" with
    // the decoder and query selection inside it.
    return std::map<std::string, double>{{"preprocess", m["preprocess"]}, {"encoder", m["detector"]},
                                         {"filter", m["filter"]},         {"hand_decoder", m["hand_decoder"]},
                                         {"solver", m["solver"]},         {"total", m["total"]}};
  };
  r.first = conv(j["first_ms"]);
  r.med = conv(j["median_ms"]);
  r.decode_ms = j.value("decode_ms", -1.0);
  r.extra["torch"] = j["torch"];
  r.extra["threads"] = j["threads"];
  return r;
}

}  // namespace

int bench_model(const std::vector<std::string>& args) {
  if (wants_help(args)) {
    std::fputs(kHelp, stdout);
    return 0;
  }
  const ParsedArgs a = parse_args(
      args, {"--model", "--image", "--K", "--K-json", "--reps", "--backends", "--box-threshold", "--profile"},
      {"--json"}, "bench --image");
  if (!a.has("--image")) throw InputError("needs --image IMG (see scalehp bench --image --help)");
  // A comma list of backends, each named once: a name outside it ran nothing and printed an
  // empty table.
  const std::string which = a.get("--backends", "cpu,vulkan,torch");
  std::vector<std::string> backends;
  for (size_t pos = 0; pos <= which.size();) {
    const size_t comma = std::min(which.find(',', pos), which.size());
    const std::string name = which.substr(pos, comma - pos);
    if ((name != "cpu" && name != "vulkan" && name != "torch") ||
        std::find(backends.begin(), backends.end(), name) != backends.end())
      throw InputError(
          "--backends must list some of cpu, vulkan and torch, each once (comma-separated), got '" + which +
          "'");
    backends.push_back(name);
    pos = comma + 1;
  }
  // The PyTorch reference reads the model and the image again, which a pipe cannot give twice.
  const bool with_torch = std::find(backends.begin(), backends.end(), "torch") != backends.end();
  for (const char* what : {"model", "image"})
    if (with_torch && a.get(std::string("--") + what) == "-")
      throw InputError(
          std::string("--") + what + " -: the PyTorch reference reads the " + what +
          " again, which a pipe cannot give twice: name its file, or leave torch out of --backends");
  check_one_stdin(a.get("--image") == "-", "--image -", a.get("--model") == "-", "--model -");
  // Bounded to fit an int: --reps 3000000000 ran "a median of -1294967296 runs" and failed in map::at.
  const int reps = int(parse_count("--reps", a.get("--reps", "5"), 1, 100000));
  const int profile = a.has("--profile") ? int(parse_count("--profile", a.get("--profile"), 1, 100000)) : 0;
  const double thr = a.has("--box-threshold") ? parse_score("--box-threshold", a.get("--box-threshold")) : -1;
  const std::string image = stdin_path(a.get("--image"), "--image -", "image");
  const std::vector<uint8_t> file = read_file_bytes(image, "image file");
  const RgbImage img = decode_image(file, image);
  // Decoding, timed apart from the pipeline (which starts from RGB), the same for
  // every backend: the file's bytes, already read, to RGB.
  std::vector<double> decode;
  for (int i = 0; i < reps; ++i) {
    const auto t0 = std::chrono::steady_clock::now();
    decode_image(file, image);
    decode.push_back(
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
  }
  const double decode_ms = median(decode);
  const Intrinsics<double> K = one_image_K(a, img.width, img.height);
  const std::string model_path = a.get("--model").empty() ? default_model_path() : a.get("--model");
  std::shared_ptr<Model> model = open_model(a.get("--model"));
  std::vector<Result> results;
  for (const char* b : {"cpu", "vulkan", "torch"}) {
    if (std::find(backends.begin(), backends.end(), b) == backends.end()) continue;
    std::fprintf(stderr, "bench: %s ...\n", b);
    if (std::string(b) == "torch") {
      results.push_back(bench_torch(model_path, image, K, reps, thr));
    } else {
      results.push_back(bench_engine(model, b, img, K, reps, thr, profile));
      results.back().decode_ms = decode_ms;
    }
  }
  nlohmann::json j;
  j["image"] = image;
  j["size"] = {img.width, img.height};
  j["reps"] = reps;
  j["threads"] = usable_cpus();
  for (const Result& r : results)
    j[r.name] = {{"first_ms", r.first},
                 {"median_ms", r.med},
                 {"hands", r.hands},
                 {"decode_ms", r.decode_ms},
                 {"info", r.extra}};
  if (a.on("--json")) {
    std::printf("%s\n", json_io::text(j, 1).c_str());
    return 0;
  }
  std::printf(
      "%s (%dx%d), median of %d runs after a first (cold) run, ms; %u usable CPUs (the reference runs that "
      "many threads)\n",
      image.c_str(), img.width, img.height, reps, usable_cpus());
  std::printf("%-16s", "stage");
  for (const Result& r : results) std::printf(" %12s", r.name.c_str());
  std::printf("\n");
  for (const std::string& s : kStages) {
    std::printf("%-16s", s.c_str());
    for (const Result& r : results) {
      auto it = r.med.find(s);
      if (it == r.med.end()) std::printf(" %12s", "(in encoder)");
      else std::printf(" %12.2f", it->second);
    }
    std::printf("\n");
  }
  std::printf("%-16s", "first run");
  for (const Result& r : results) std::printf(" %12.2f", r.first.at("total"));
  std::printf("\n%-16s", "hands");
  for (const Result& r : results) std::printf(" %12zu", r.hands);
  std::printf("\n%-16s", "decode (apart)");
  for (const Result& r : results) std::printf(" %12.2f", r.decode_ms);
  std::printf("\n");
  const Result* torch = nullptr;
  for (const Result& r : results)
    if (r.name == "torch") torch = &r;
  for (const Result& r : results) {
    if (r.name == "torch") continue;
    std::string dominant;
    double most = -1;
    for (const std::string& s : kStages)
      if (s != "total" && r.med.count(s) && r.med.at(s) > most) most = r.med.at(s), dominant = s;
    std::printf("%s: dominant stage %s (%.0f%% of the total)", r.name.c_str(), dominant.c_str(),
                100 * most / std::max(1e-9, r.med.at("total")));
    if (torch) std::printf("; %.2fx the PyTorch reference's speed", torch->med.at("total") / r.med.at("total"));
    std::printf("\n");
    if (torch && torch->decode_ms > 0 && r.name == results.front().name)
      std::printf("decode: the file to RGB in %.2f ms, %.2fx the reference's decode_rgb (not in the total)\n",
                  r.decode_ms, torch->decode_ms / std::max(1e-9, r.decode_ms));
    if (r.extra.contains("profile")) {
      std::fputs(r.extra.contains("weights_bytes")
                     ? "  costliest nodes (timestamped engine; ms from the previous dispatch's timestamp,\n"
                       "  summed over a node's dispatches, median of the runs; * = every layer or level):\n"
                     : "  costliest nodes (ms of each node, summed over a pattern's nodes, median of the\n"
                       "  runs; * = every layer or level):\n",
                 stdout);
      for (const nlohmann::json& p : r.extra["profile"])
        std::printf("    %8.3f ms  %4d  %-16s %s\n", p["ms"].get<double>(), p["dispatches"].get<int>(),
                    p["stage"].get<std::string>().c_str(), p["node"].get<std::string>().c_str());
    }
    if (r.extra.contains("cpu_activation_bytes")) {
      const nlohmann::json& x = r.extra;
      auto mib = [](const nlohmann::json& v) { return v.get<double>() / 1048576; };
      std::printf("  %s activations (MiB, held after the last run; without memory reuse):\n", r.name.c_str());
      double held = 0, without = 0;
      for (const auto& [stage, bytes] : x["cpu_activation_bytes"].items()) {
        const double w = mib(x["cpu_activation_bytes_without_reuse"][stage]);
        std::printf("    %-34s %10.2f %10.2f\n", stage.c_str(), mib(bytes), w);
        held += mib(bytes), without += w;
      }
      std::printf("    %-34s %10.2f %10.2f\n", "all stages", held, without);
    }
    if (r.extra.contains("weights_bytes")) {
      const nlohmann::json& x = r.extra;
      auto mib = [](const nlohmann::json& v) { return v.get<double>() / 1048576; };
      std::string per_stage;
      for (const auto& [stage, n] : x["stage_dispatches"].items())
        per_stage += (per_stage.empty() ? "" : ", ") + stage + " " + std::to_string(n.get<size_t>());
      std::printf("  dispatches (one submit per stage): %s\n", per_stage.c_str());
      std::printf(
          "  backbone/encoder split from a second engine with a timestamp query after every dispatch\n"
          "  (backbone %.0f%% of the encoder graph; that engine's total: %.2f ms)\n",
          100 * x["backbone_share_of_encoder_graph"].get<double>(),
          x["total_ms_with_timestamps"].get<double>());
      std::printf("  device memory (MiB):\n");
      std::printf("    %-34s %8.2f\n", "model weights (float32)", mib(x["model_weight_bytes"]));
      std::printf("    %-34s %8.2f\n", "weight arenas (as uploaded)", mib(x["weights_bytes"]));
      for (const auto& [stage, bytes] : x["stage_activation_bytes"].items())
        std::printf("    %-34s %8.2f\n", ("activations: " + stage).c_str(), mib(bytes));
      std::printf("    %-34s %8.2f\n", "activation arenas (allocated)", mib(x["activation_bytes"]));
      std::printf("    %-34s %8.2f\n", "peak (weight + activation arenas)", mib(x["peak_bytes"]));
      std::printf("    %-34s %8.2f  (model weights + 1.5 x largest stage %.2f)\n", "bound", mib(x["bound_bytes"]),
                  mib(x["largest_stage_activation_bytes"]));
      std::printf("    memory: %s\n", x["memory_within_bound"].get<bool>() ? "PASS (peak within the bound)"
                                                                           : "FAIL (peak above the bound)");
      std::printf("    %-34s %8.2f  (peak with them: %.2f)\n", "graph input arenas (host-visible)",
                  mib(x["input_bytes"]), mib(x["peak_bytes"]) + mib(x["input_bytes"]));
    }
  }
  return 0;
}

}  // namespace scalehp::cli
