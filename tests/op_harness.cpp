#include "op_harness.h"

#include <cfloat>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <memory>
#include <sstream>

#include "backend_cpu.h"
#include "backend_vulkan.h"

namespace scalehp::test {

// Every validation message fails the test that is running when it arrives.
static const bool hook_installed = [] {
  set_validation_hook([](const std::string& m) { ADD_FAILURE() << "Vulkan validation " << m; });
  return true;
}();

Context& context() {
  static std::unique_ptr<Context> ctx = std::make_unique<Context>();
  return *ctx;
}

std::string describe(const std::string& op, const Case& c) {
  std::ostringstream s;
  s << op << "(";
  for (size_t i = 0; i < c.inputs.size(); ++i) s << (i ? ", " : "") << shape_str(c.inputs[i]);
  s << ")";
  if (!c.attrs.all().empty()) s << " " << c.attrs.to_string();
  if (c.adjust) s << " (adjusted inputs)";
  return s.str();
}

HostTensor random_tensor(const Shape& shape, std::mt19937& rng, float lo, float hi) {
  HostTensor t(shape);
  std::uniform_real_distribution<float> u(lo, hi);
  for (int64_t i = 0; i < t.numel(); ++i) t.f32()[i] = u(rng);
  return t;
}

std::vector<HostTensor> random_inputs(const OpDef& def, const Case& c, std::mt19937& rng) {
  return scalehp::random_inputs(def, c.inputs, c.attrs, rng);
}

static double element(const HostTensor& t, int64_t i) {
  return t.dtype == DType::F32 ? t.f32()[i] : t.i32()[i];
}

double max_rel_error(const HostTensor& got, const HostTensor& want, int64_t* worst, double floor) {
  double max_err = 0, max_ref = 0;
  int64_t at = -1;
  for (int64_t i = 0; i < want.numel(); ++i) {
    const double w = element(want, i), g = element(got, i);
    if (std::isfinite(w)) max_ref = std::max(max_ref, std::abs(w));
    double e = std::isfinite(w) ? (std::isfinite(g) ? std::abs(g - w) : INFINITY) : (g == w ? 0 : INFINITY);
    if (e > max_err || at < 0) max_err = e, at = i;
  }
  if (worst) *worst = at;
  max_ref = std::max(max_ref, floor);
  return max_ref > 0 ? max_err / max_ref : max_err;
}

double max_elementwise_error(const HostTensor& got, const HostTensor& want, int64_t* worst) {
  double max_err = 0;
  int64_t at = -1;
  for (int64_t i = 0; i < want.numel(); ++i) {
    const double w = element(want, i), g = element(got, i);
    const double e = std::isfinite(w)
                         ? (std::isfinite(g) ? std::abs(g - w) / (std::abs(w) + FLT_MIN) : INFINITY)
                         : (g == w ? 0 : INFINITY);
    if (e > max_err || at < 0) max_err = e, at = i;
  }
  if (worst) *worst = at;
  return max_err;
}

Graph op_graph(const OpDef& def, const Case& c, const std::vector<HostTensor>& in) {
  Graph g;
  std::vector<TensorId> ids;
  for (size_t i = 0; i < in.size(); ++i) {
    const std::string& name = def.inputs[i].name;
    if (in[i].shape.empty() && def.inputs[i].optional) {
      ids.push_back(kNoTensor);
      continue;
    }
    bool w = std::find(c.weights.begin(), c.weights.end(), name) != c.weights.end();
    ids.push_back(w ? g.weight(name, in[i]) : g.input(name, in[i].shape, in[i].dtype));
  }
  for (TensorId t : g.add(def.name, ids, c.attrs, "out")) g.keep(t);
  return g;
}

static std::vector<std::string> output_names(const OpDef& def) {
  std::vector<std::string> names;
  for (const std::string& o : def.outputs) names.push_back(def.outputs.size() == 1 ? "out" : "out." + o);
  return names;
}

void set_op_inputs(Backend& b, const Graph& g, const OpDef& def, const std::vector<HostTensor>& in) {
  for (size_t i = 0; i < in.size(); ++i) {
    const std::string& name = def.inputs[i].name;
    if (g.has(name) && g.tensor(g.find(name)).kind == GraphTensor::Input) b.set_input(name, in[i]);
  }
}

::testing::AssertionResult parity(const std::string& op, const Case& c, double rel_bound, uint32_t seed) {
  const OpDef& def = get_op(op);
  const auto t0 = std::chrono::steady_clock::now();
  Context& ctx = context();
  if (!ctx.validation())
    return ::testing::AssertionFailure()
           << describe(op, c)
           << ": the Vulkan validation layer is off; run with SCALEHP_VALIDATION=1 "
              "(ctest sets it), so that a parity check also checks the API use";
  std::mt19937 rng(seed);
  std::vector<HostTensor> in = random_inputs(def, c, rng);
  if (c.adjust) c.adjust(in);
  Graph g = op_graph(def, c, in);
  CpuBackend cpu(g);
  set_op_inputs(cpu, g, def, in);
  cpu.run();
  size_t messages = ctx.validation_messages().size();
  // Views off: a view op's own kernel runs (views are tested on graphs, engine_test.cpp).
  VulkanOptions no_views;
  no_views.views = false;
  VulkanBackend vk(ctx, g, no_views);
  set_op_inputs(vk, g, def, in);
  // Two poisons: NaN, then a huge finite value (-6.3e18), which no comparison with
  // a NaN reference can excuse.
  for (int pass = 0; pass < 2; ++pass) {
    const uint32_t poison = pass == 0 ? 0x7fc00000u : 0xdeadbeefu;
    vk.poison(poison);
    vk.run();
    // Outside the outputs, the arena holds the poison still: a kernel that writes past its
    // output (a bounds check off by a row) shows here, not only under GPU-assisted validation.
    if (const std::string stray = vk.stray_writes(poison); !stray.empty())
      return ::testing::AssertionFailure()
             << describe(op, c) << " (inputs of seed " << seed << "): a write outside "
             << "every output, on " << (pass ? "re-submit" : "first submit") << ": " << stray;
    // Nor does it write into its inputs.
    for (size_t i = 0; i < in.size(); ++i) {
      const std::string& name = def.inputs[i].name;
      if (!g.has(name) || g.tensor(g.find(name)).kind != GraphTensor::Input) continue;
      const HostTensor now = vk.read(name);
      if (now.bytes != in[i].bytes)
        return ::testing::AssertionFailure()
               << describe(op, c) << ": input " << name << " changed in the run";
    }
    for (const std::string& name : output_names(def)) {
      HostTensor want = cpu.read(name), got = vk.read(name);
      // The failure of one measure past its bound, naming the case, the output and the element.
      auto failed = [&](const char* measure, double err, double bound, int64_t worst) {
        std::ostringstream fail;
        fail << describe(op, c) << " (inputs of seed " << seed << "): output " << name << " "
             << shape_str(want.shape) << " differs on " << (pass ? "re-submit" : "first submit") << ": "
             << measure << " " << err << " > bound " << bound;
        if (worst >= 0 && want.dtype == DType::F32)
          fail << "; worst element " << worst << ": vulkan " << got.f32()[worst] << ", reference "
               << want.f32()[worst];
        return ::testing::AssertionFailure() << fail.str();
      };
      int64_t worst = -1;
      double err = max_rel_error(got, want, &worst, c.floor);
      if (pass == 0 && std::getenv("SCALEHP_PARITY_LOG"))
        std::printf("parity %s: %s error %.3g (bound %.3g), %.0f ms\n", describe(op, c).c_str(), name.c_str(),
                    err, rel_bound,
                    std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
      if (!(err <= rel_bound)) return failed("max-norm relative error", err, rel_bound, worst);
      if (c.elementwise > 0) {
        const double own = max_elementwise_error(got, want, &worst);
        if (!(own <= c.elementwise))
          return failed("an element's own relative error", own, c.elementwise, worst);
      }
    }
  }
  if (vk.recordings() != 1)
    return ::testing::AssertionFailure() << describe(op, c) << ": recorded " << vk.recordings() << " times";
  if (ctx.validation_messages().size() != messages)
    return ::testing::AssertionFailure()
           << describe(op, c) << ": " << ctx.validation_messages().size() - messages
           << " validation messages, first: " << ctx.validation_messages()[messages];
  return ::testing::AssertionSuccess();
}

static std::vector<HostTensor> run_on(Backend& b, const OpDef& def, const Graph& g,
                                      const std::vector<HostTensor>& in) {
  set_op_inputs(b, g, def, in);
  b.run();
  std::vector<HostTensor> out;
  for (const std::string& name : output_names(def)) out.push_back(b.read(name));
  return out;
}

std::vector<HostTensor> reference(const std::string& op, const std::vector<HostTensor>& inputs,
                                  const Attrs& attrs) {
  const OpDef& def = get_op(op);
  Case c{{}, attrs, {}};
  for (const HostTensor& t : inputs) c.inputs.push_back(t.shape);
  Graph g = op_graph(def, c, inputs);
  CpuBackend cpu(g);
  return run_on(cpu, def, g, inputs);
}

std::vector<HostTensor> on_vulkan(const std::string& op, const std::vector<HostTensor>& inputs,
                                  const Attrs& attrs) {
  return on_vulkan_poisoned_with(0x7fc00000u, op, inputs, attrs);
}

static std::vector<HostTensor> on_vulkan_with(uint32_t poison, bool check_values, const std::string& op,
                                              const std::vector<HostTensor>& inputs, const Attrs& attrs) {
  const OpDef& def = get_op(op);
  Case c{{}, attrs, {}};
  for (const HostTensor& t : inputs) c.inputs.push_back(t.shape);
  Graph g = op_graph(def, c, inputs);
  VulkanOptions no_views;
  no_views.views = false;
  no_views.check_values = check_values;
  VulkanBackend vk(context(), g, no_views);
  vk.poison(poison);
  return run_on(vk, def, g, inputs);
}

::testing::AssertionResult refused_with(const std::function<void()>& f, const std::string& want) {
  try {
    f();
  } catch (const InputError& e) {
    if (std::string(e.what()).find(want) != std::string::npos) return ::testing::AssertionSuccess();
    return ::testing::AssertionFailure() << e.what();
  }
  return ::testing::AssertionFailure() << "not refused";
}

std::vector<HostTensor> on_vulkan_poisoned_with(uint32_t poison, const std::string& op,
                                                const std::vector<HostTensor>& inputs, const Attrs& attrs) {
  return on_vulkan_with(poison, true, op, inputs, attrs);
}

std::vector<HostTensor> on_vulkan_unchecked(const std::string& op, const std::vector<HostTensor>& inputs,
                                            const Attrs& attrs) {
  return on_vulkan_with(0x7fc00000u, false, op, inputs, attrs);
}

}  // namespace scalehp::test
