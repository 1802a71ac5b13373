#pragma once
// The parity harness every op test uses: run one op on the Vulkan backend and
// on the CPU backend (the Eigen reference) on fresh random inputs (a new seed
// each run of the binary, SCALEHP_TEST_SEED to repeat one), with the Vulkan
// activations poisoned before each run (NaN, then a huge finite value), and compare.
//
//   TEST(Softmax, MatchesReference) {
//     for (auto& c : std::vector<scalehp::test::Case>{{{{7, 43}}}, {{{300, 1000}}}})
//       EXPECT_TRUE(scalehp::test::parity("softmax", c, 1e-5));
//   }
//
// The error measure is the max-norm relative error max|v - c| / max|c| over
// each output (and, where a case asks, each element's own, Case::elementwise); NaN
// or Inf where the reference is finite is always a failure.
// Any Vulkan validation message during a test fails that test (the hook is
// installed by op_harness.cpp for the whole test binary), and parity() refuses
// to run without the layer (SCALEHP_VALIDATION=1; ctest sets it).
#include <gtest/gtest.h>

#include <functional>
#include <random>
#include <string>
#include <vector>

#include "error.h"
#include "graph.h"
#include "op.h"
#include "ops_random.h"
#include "vk_context.h"

namespace scalehp::test {

// One Context per test process (creating one costs ~100 ms with validation).
Context& context();

struct Case {
  std::vector<Shape> inputs;  // empty shape: leave an optional input out
  Attrs attrs = {};
  std::vector<std::string> weights = {};  // inputs placed as graph weights (constants)
  // Applied to the random inputs before the run: values far from [-1, 1] (a large
  // offset, a wide range) where the op must stay exact, e.g. softmax's max subtraction.
  std::function<void(std::vector<HostTensor>&)> adjust = {};
  // Also bounds each element by itself: |v - c| <= elementwise * (|c| + FLT_MIN) (0: off), for
  // outputs whose values span many orders of magnitude (softmax, sigmoid or exp of a wide
  // input), where an error confined to the small values hides under the max-norm. FLT_MIN
  // lets a device flush a subnormal result to zero.
  double elementwise = 0;
  // The max-norm's denominator is at least this (0: max|c| alone), for an op whose output
  // crosses zero with an error that does not shrink there: a lone logit near 0 of
  // inverse_sigmoid carries the input's rounding as an absolute error, any size relative.
  double floor = 0;
};

std::string describe(const std::string& op, const Case& c);

HostTensor random_tensor(const Shape& shape, std::mt19937& rng, float lo = -1.f, float hi = 1.f);
// Uniform [-1,1] noise (ints in [0,10) for int inputs), then OpDef::randomize.
std::vector<HostTensor> random_inputs(const OpDef& def, const Case& c, std::mt19937& rng);

// max|got - want| / max(max|want|, floor); +inf when got has a NaN/Inf where want is finite.
double max_rel_error(const HostTensor& got, const HostTensor& want, int64_t* worst = nullptr,
                     double floor = 0);
// max |got - want| / (|want| + FLT_MIN) over the elements (Case::elementwise); +inf likewise.
double max_elementwise_error(const HostTensor& got, const HostTensor& want, int64_t* worst = nullptr);

// Runs `op` on both backends (Vulkan twice: first submit and re-submit) and
// checks every output within `rel_bound`. Failure messages name the op,
// shapes, attributes, the inputs' seed (a test that passes testing::test_seed()
// repeats with SCALEHP_TEST_SEED set to it), output, worst element and error.
::testing::AssertionResult parity(const std::string& op, const Case& c, double rel_bound,
                                  uint32_t seed = testing::test_seed());

// The one-op graph parity() runs: `def`'s inputs by name (Case::weights as graph
// weights, an empty optional one left out), its outputs kept as "out" (one) or
// "out.<name>"; and the setting of those inputs that are graph inputs.
Graph op_graph(const OpDef& def, const Case& c, const std::vector<HostTensor>& in);
void set_op_inputs(Backend& b, const Graph& g, const OpDef& def, const std::vector<HostTensor>& in);

// Runs the CPU reference alone on given inputs (hand-computed cases).
std::vector<HostTensor> reference(const std::string& op, const std::vector<HostTensor>& inputs,
                                  const Attrs& attrs);
// Runs the Vulkan implementation alone on given inputs, its activations
// poisoned with NaN first; the second with another pattern (a float's bits),
// for an op that writes NaN on purpose.
std::vector<HostTensor> on_vulkan(const std::string& op, const std::vector<HostTensor>& inputs,
                                  const Attrs& attrs);
std::vector<HostTensor> on_vulkan_poisoned_with(uint32_t poison, const std::string& op,
                                                const std::vector<HostTensor>& inputs, const Attrs& attrs);
// Whether f throws an InputError whose message holds `want` (the message, where it does not).
::testing::AssertionResult refused_with(const std::function<void()>& f, const std::string& want);

// on_vulkan without OpDef::check_value on the inputs (VulkanOptions::check_values): the
// kernel's own guards on values the backend would refuse.
std::vector<HostTensor> on_vulkan_unchecked(const std::string& op, const std::vector<HostTensor>& inputs,
                                            const Attrs& attrs);

}  // namespace scalehp::test
