// `scalehp bench ops`: every registered op at ScaleHP's shapes on Vulkan and on
// the CPU backend in the same run; the GEMM table against Eigen's GEMM; the
// per-dispatch overhead of a long graph in one submit.
#include <unistd.h>

#include <Eigen/Core>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <memory>
#include <set>
#include <string>

#include "backend_cpu.h"
#include "backend_vulkan.h"
#include "command.h"
#include "error.h"
#include "model_cli.h"
#include "op.h"
#include "parallel.h"

namespace {

using namespace scalehp;
using Clock = std::chrono::steady_clock;

double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]);
}

struct Options {
  std::string filter, device, only;  // only: ops | gemm | overhead
  bool validation = false;
  int max_reps = 10;
  double budget_ms = 400;  // per measurement, after the warm-up run
};

// Whether --filter selects the op `name`: it is part of the name (no filter selects every op).
bool selected(const Options& o, const std::string& name) {
  return o.filter.empty() || name.find(o.filter) != std::string::npos;
}

// Runs f until it has max_reps samples or spent the budget (at least 3
// samples, or 2 when they took more than 1.5 s together).
template <class F>
std::vector<double> repeat(const Options& o, F f) {
  std::vector<double> t;
  double spent = 0;
  while (int(t.size()) < o.max_reps && (t.size() < 3 || spent < o.budget_ms) &&
         !(t.size() >= 2 && spent > 1500)) {
    t.push_back(f());
    spent += t.back();
  }
  return t;
}

bool tty() { return isatty(2); }

void progress(const std::string& s) {
  if (tty())
    std::fprintf(stderr, "\r\033[K%s", s.c_str());
  else
    std::fprintf(stderr, "%s\n", s.c_str());
}

struct VulkanTiming {
  double wall_ms, gpu_ms;  // medians: submit-and-wait, and the timestamps' span
};

// One warm-up run (lavapipe compiles pipelines at their first dispatch), then
// the medians of the repeated runs.
VulkanTiming time_vulkan(VulkanBackend& vk, const Options& o) {
  vk.run();
  std::vector<double> gpu;
  const std::vector<double> wall = repeat(o, [&] {
    auto t0 = Clock::now();
    vk.run();
    double ms = ms_since(t0);
    gpu.push_back(vk.sequence().gpu_ms());
    return ms;
  });
  return {median(wall), median(gpu)};
}

struct Row {
  double vk_gpu, vk_wall, cpu, gflop;
  double rel;  // max-norm relative difference of the Vulkan outputs from the CPU backend's
};

// Every case's Vulkan outputs are checked against the CPU backend's: the same
// bound as tests/bench_shapes_test.cpp, so that `bench ops` on a user's device
// is also a check of every kernel there at ScaleHP's shapes.
constexpr double kCheckBound = 1e-4;

// max|v - c| / max|c| over the elements (exact for int outputs); +inf where
// either side holds a NaN or an infinity the other lacks, or the sizes differ.
double rel_difference(const HostTensor& v, const HostTensor& c) {
  if (v.numel() != c.numel() || v.dtype != c.dtype) return INFINITY;
  double num = 0, den = 0;
  for (int64_t i = 0; i < c.numel(); ++i) {
    const double a = v.dtype == DType::I32 ? v.i32()[i] : v.f32()[i];
    const double b = c.dtype == DType::I32 ? c.i32()[i] : c.f32()[i];
    if (a == b) {  // equal infinities (masked scores) included
      if (std::isfinite(b)) den = std::max(den, std::abs(b));
      continue;
    }
    if (!std::isfinite(a) || !std::isfinite(b)) return INFINITY;
    num = std::max(num, std::abs(a - b));
    den = std::max(den, std::abs(b));
  }
  return den > 0 ? num / den : num;
}

Row bench_case(Context& ctx, const OpDef& def, const BenchCase& bc, const Options& o) {
  std::mt19937 rng(42);
  std::vector<HostTensor> in = random_inputs(def, bc.inputs, bc.attrs, rng);
  Graph g;
  std::vector<TensorId> ids;
  for (size_t i = 0; i < in.size(); ++i) {
    const std::string& name = def.inputs[i].name;
    if (in[i].empty()) {
      ids.push_back(kNoTensor);
      continue;
    }
    bool w = std::find(bc.weights.begin(), bc.weights.end(), name) != bc.weights.end();
    ids.push_back(w ? g.weight(name, in[i]) : g.input(name, in[i].shape, in[i].dtype));
  }
  std::vector<std::string> outputs;
  for (TensorId t : g.add(def.name, ids, bc.attrs, "out")) {
    g.keep(t);
    outputs.push_back(g.tensor(t).name);
  }
  auto set = [&](Backend& b) {
    for (size_t i = 0; i < in.size(); ++i)
      if (!in[i].empty() && g.tensor(g.find(def.inputs[i].name)).kind == GraphTensor::Input)
        b.set_input(def.inputs[i].name, in[i]);
  };
  Row r{};
  std::vector<HostTensor> vk_out;
  {
    VulkanOptions vo;
    vo.timestamps = true;
    vo.views = false;  // time the op's kernel, also for a view op
    VulkanBackend vk(ctx, g, vo);
    set(vk);
    const VulkanTiming t = time_vulkan(vk, o);
    r.vk_wall = t.wall_ms;
    r.vk_gpu = t.gpu_ms;
    for (const std::string& name : outputs) vk_out.push_back(vk.read(name));
  }
  {
    CpuBackend cpu(g);
    set(cpu);
    cpu.run();
    r.cpu = median(repeat(o, [&] {
      auto t0 = Clock::now();
      cpu.run();
      return ms_since(t0);
    }));
    for (size_t i = 0; i < outputs.size(); ++i)
      r.rel = std::max(r.rel, rel_difference(vk_out[i], cpu.read(outputs[i])));
  }
  std::vector<Shape> shapes;
  for (const HostTensor& t : in) shapes.push_back(t.empty() ? Shape{} : t.shape);
  r.gflop = def.flops ? def.flops(shapes, resolve_attrs(def, bc.attrs)) * 1e-9 : 0;
  return r;
}

// Returns the number of cases whose Vulkan outputs differ from the CPU's past kCheckBound.
int bench_ops(Context& ctx, const Options& o) {
  std::vector<std::pair<const OpDef*, const BenchCase*>> todo;
  for (const OpDef* d : all_ops())
    if (selected(o, d->name))
      for (const BenchCase& c : d->bench) todo.push_back({d, &c});
  std::printf("## ops (median; Vulkan GPU time from timestamps, wall time includes submit and wait)\n");
  std::printf("%-16s %-42s %10s %10s %10s %9s %9s %8s %10s\n", "op", "case", "vk gpu ms", "vk wall ms",
              "cpu ms", "vk GF/s", "cpu GF/s", "cpu/vk", "vk-cpu rel");
  cli::flush_stdout();
  int mismatches = 0;
  for (size_t i = 0; i < todo.size(); ++i) {
    const OpDef& d = *todo[i].first;
    const BenchCase& c = *todo[i].second;
    progress("[" + std::to_string(i + 1) + "/" + std::to_string(todo.size()) + "] " + d.name + " " + c.label);
    Row r = bench_case(ctx, d, c, o);
    if (tty()) std::fprintf(stderr, "\r\033[K");
    char vg[16] = "-", cg[16] = "-";
    if (r.gflop > 0) {
      std::snprintf(vg, sizeof vg, "%.1f", r.gflop / (r.vk_gpu * 1e-3));
      std::snprintf(cg, sizeof cg, "%.1f", r.gflop / (r.cpu * 1e-3));
    }
    const bool off = !(r.rel <= kCheckBound);
    mismatches += off;
    std::printf("%-16s %-42s %10.3f %10.3f %10.3f %9s %9s %8.2f %10.1e%s\n", d.name.c_str(), c.label.c_str(),
                r.vk_gpu, r.vk_wall, r.cpu, vg, cg, r.cpu / r.vk_wall, r.rel, off ? "  MISMATCH" : "");
    cli::flush_stdout();
  }
  std::printf("outputs against the CPU backend: %d of %zu cases differ by more than %.0e%s\n", mismatches,
              todo.size(), kCheckBound, mismatches ? " (MISMATCH above)" : "");
  return mismatches;
}

// linear without bias against a bare Eigen GEMM (row-major X · Wᵀ), as in the
// CPU backend, at the shapes of the performance target. Returns the number of
// shapes whose Vulkan output differs from the CPU's past kCheckBound.
int bench_gemm(Context& ctx, const Options& o) {
  const OpDef& lin = get_op("linear");
  std::printf("\n## GEMM: linear on Vulkan vs Eigen GEMM (%u threads), GFLOP/s\n", cpu_threads());
  std::printf("%-22s %10s %10s %10s %10s %8s %10s\n", "M x K x N", "vk ms", "vk GF/s", "eigen ms",
              "eigen GF/s", "vk/eigen", "vk-cpu rel");
  int mismatches = 0;
  const int64_t shapes[][3] = {{1000, 256, 256},  {5000, 256, 256},  {20000, 256, 256},
                               {1000, 256, 2048}, {5000, 256, 2048}, {20000, 256, 2048}};
  int i = 0;
  for (auto& s : shapes) {
    const int64_t M = s[0], K = s[1], N = s[2];
    progress("[gemm " + std::to_string(++i) + "/6] " + std::to_string(M) + "x" + std::to_string(K) + "x" +
             std::to_string(N));
    BenchCase bc{"", {{M, K}, {N, K}}, {}, {"w"}};
    Row r = bench_case(ctx, lin, bc, o);
    using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
    RowMat X = RowMat::Random(M, K), W = RowMat::Random(N, K), Y(M, N);
    auto gemm = [&] {  // one Eigen GEMM per core on a block of rows
      parallel_for(M, 2.0 * M * N * K, [&](int64_t r0, int64_t r1) {
        Y.middleRows(r0, r1 - r0).noalias() = X.middleRows(r0, r1 - r0) * W.transpose();
      });
    };
    gemm();
    double eig = median(repeat(o, [&] {
      auto t0 = Clock::now();
      gemm();
      return ms_since(t0);
    }));
    if (tty()) std::fprintf(stderr, "\r\033[K");
    double gf = 2.0 * M * N * K * 1e-9;
    char label[64];
    std::snprintf(label, sizeof label, "%lld x %lld x %lld", (long long)M, (long long)K, (long long)N);
    const bool off = !(r.rel <= kCheckBound);
    mismatches += off;
    std::printf("%-22s %10.3f %10.1f %10.3f %10.1f %8.2f %10.1e%s\n", label, r.vk_gpu, gf / (r.vk_gpu * 1e-3),
                eig, gf / (eig * 1e-3), eig / r.vk_gpu, r.rel, off ? "  MISMATCH" : "");
    cli::flush_stdout();
  }
  return mismatches;
}

// Median wall time of one submit of n tiny dispatches: a chain (each reads
// what the one before wrote, so a barrier before every dispatch) or n
// independent ones (each reads the input, writes its own output: no barrier).
struct Chain {
  double wall_ms, gpu_ms;
  uint64_t peak_bytes, total_bytes;  // activation arena vs the sum of intermediates
  int barriers;
};
Chain time_chain(Context& ctx, const Options& o, int n, bool timestamps, bool independent) {
  Graph g;
  TensorId x = g.input("x", {64});
  TensorId t = x;
  for (int i = 0; i < n; ++i) {
    const std::string name = "n" + std::to_string(i);
    if (independent) {
      g.keep(g.add1("relu", {x}, {}, name));
      continue;
    }
    t = g.add1(i % 2 ? "relu" : "add", i % 2 ? std::vector<TensorId>{t} : std::vector<TensorId>{t, x}, {}, name);
  }
  if (!independent) g.keep(t);
  HostTensor xv({64});
  xv.fill(0.5f);
  VulkanOptions vo;
  vo.timestamps = timestamps;
  VulkanBackend vk(ctx, g, vo);
  vk.set_input("x", xv);
  const VulkanTiming timing = time_vulkan(vk, o);
  return {timing.wall_ms, timestamps ? timing.gpu_ms : 0.0, vk.peak_activation_bytes(),
          vk.total_activation_bytes(), int(vk.sequence().barrier_count())};
}

// The cost of a dispatch in a recorded command buffer: an n-dispatch submit
// against a 1-dispatch submit, with and without timestamp queries and
// barriers, so the overhead can be told apart from what profiling adds.
void bench_overhead(Context& ctx, const Options& o) {
  const int n = 200;
  const char* lp = std::getenv("LP_NUM_THREADS");
  std::printf("\n## per-dispatch overhead: %d dispatches (64 elements each), one command buffer, one submit\n", n);
  std::printf("(LP_NUM_THREADS=%s; per dispatch = (%d-dispatch submit - 1-dispatch submit) / %d)\n",
              lp ? lp : "unset", n, n - 1);
  std::printf("%-34s %10s %10s %9s %13s\n", "graph", "submit ms", "1-disp ms", "barriers", "us/dispatch");
  struct Variant {
    const char* name;
    bool timestamps, independent;
  };
  const Variant variants[] = {{"chain, timestamps per dispatch", true, false},
                              {"chain, no timestamps", false, false},
                              {"independent, no timestamps", false, true},
                              {"independent, timestamps", true, true}};
  Chain last{};
  int done = 0;
  for (const Variant& v : variants) {
    progress("[overhead " + std::to_string(++done) + "/4] " + v.name);
    Chain one = time_chain(ctx, o, 1, v.timestamps, v.independent);
    Chain many = time_chain(ctx, o, n, v.timestamps, v.independent);
    if (tty()) std::fprintf(stderr, "\r\033[K");
    std::printf("%-34s %10.3f %10.3f %9d %13.1f\n", v.name, many.wall_ms, one.wall_ms, many.barriers,
                1e3 * (many.wall_ms - one.wall_ms) / (n - 1));
    cli::flush_stdout();
    if (!v.independent && v.timestamps) last = many;
  }
  std::printf("GPU span of the timed chain: %.3f ms (%.1f us per dispatch)\n", last.gpu_ms, 1e3 * last.gpu_ms / n);
  std::printf("activation arena of the chain: peak %llu bytes for %llu bytes of intermediates (lifetime reuse)\n",
              (unsigned long long)last.peak_bytes, (unsigned long long)last.total_bytes);
}

int run_bench(const std::vector<std::string>& args) {
  // The pipeline's options in any order (`bench --reps 2 --image IMG` was "unknown benchmark
  // '--reps'"): any word --image or --model outside `bench ops` picks it.
  const bool pipeline = !args.empty() && args[0] != "ops" &&
                        std::any_of(args.begin(), args.end(),
                                    [](const std::string& a) { return a == "--image" || a == "--model"; });
  if (args.empty() || (!pipeline && cli::wants_help(args))) {
    std::printf(
        "usage: scalehp bench ops [--filter OP] [--only ops|gemm|overhead] [--reps N] [--device D] "
        "[--validation]\n"
        "       scalehp bench --image IMG [--model FILE] ... (the whole pipeline; --image --help)\n\n"
        "Times every registered op at ScaleHP's shapes on Vulkan and on the CPU backend, linear\n"
        "against Eigen's GEMM, and the per-dispatch overhead of a 200-dispatch submit. Each case's\n"
        "Vulkan outputs are compared with the CPU backend's (max-norm relative difference, column\n"
        "vk-cpu rel); a case past 1e-4 is marked MISMATCH and the command exits 1. --reps N: at\n"
        "most N timed runs a case (3 to 100000, default 10), fewer past the case's time budget.\n");
    if (args.empty()) throw InputError("missing what to benchmark: scalehp bench ops");
    return 0;
  }
  if (pipeline) return scalehp::cli::bench_model(args);
  if (args[0] != "ops") throw InputError("unknown benchmark '" + args[0] + "' (known: ops, --image IMG)");
  Options o;
  std::set<std::string> given;  // a second --filter replaced the first without a word
  for (size_t i = 1; i < args.size(); ++i) {
    if (!given.insert(args[i]).second) throw InputError(args[i] + " is given twice");
    auto value = [&]() -> const std::string& { return cli::option_value(args, &i); };
    if (args[i] == "--filter")
      o.filter = value();
    else if (args[i] == "--reps")  // the median of at least 3 runs (it took --reps 1 as 3, unsaid)
      o.max_reps = int(cli::parse_count("--reps", value(), 3, 100000));
    else if (args[i] == "--only")
      o.only = value();
    else if (args[i] == "--device")
      o.device = value();
    else if (args[i] == "--validation")
      o.validation = true;
    else
      throw InputError("unexpected argument '" + args[i] + "'");
  }
  // Options that select nothing are refused: each ran no case and exited 0.
  if (!o.only.empty() && o.only != "ops" && o.only != "gemm" && o.only != "overhead")
    throw InputError("--only must be ops, gemm or overhead, got '" + o.only + "'");
  const std::vector<const OpDef*> ops = all_ops();
  if (std::none_of(ops.begin(), ops.end(), [&](const OpDef* d) { return selected(o, d->name); }))
    throw InputError("--filter '" + o.filter + "' is in no op's name (scalehp op --list names them)");
  // --only gemm timed linear whatever the filter, and the overhead has no op to filter.
  if (o.only == "gemm" && !selected(o, "linear"))
    throw InputError("--only gemm times linear, which --filter '" + o.filter + "' does not select");
  if (o.only == "overhead" && !o.filter.empty())
    throw InputError("--only overhead times dispatches of no op, so --filter selects nothing there");
  ContextOptions co;
  co.device = o.device;
  if (o.validation) co.validation = 1;
  Context ctx(co);
  std::printf("# scalehp bench ops on %s (%s)\n", ctx.info().name.c_str(), ctx.info().driver.c_str());
  auto t0 = Clock::now();
  int mismatches = 0;
  if (o.only.empty() || o.only == "ops") mismatches += bench_ops(ctx, o);
  if ((o.only.empty() && selected(o, "linear")) || o.only == "gemm") mismatches += bench_gemm(ctx, o);
  if (o.only.empty() || o.only == "overhead") bench_overhead(ctx, o);
  std::printf("\ntotal %.1f s\n", ms_since(t0) * 1e-3);
  if (mismatches)
    std::fprintf(stderr,
                 "bench: %d case(s) where this device's output differs from the CPU backend's by more than "
                 "%.0e (MISMATCH in the tables)\n",
                 mismatches, kCheckBound);
  return mismatches ? 1 : 0;  // main also fails a run whose validation layer printed anything
}

}  // namespace

SCALEHP_COMMAND(bench, "bench ops [--filter OP] | bench --image IMG",
                "time every op, or the whole pipeline on one image, on Vulkan and the CPU backend", run_bench);
