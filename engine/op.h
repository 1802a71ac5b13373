#pragma once
// The op registry. Every kernels/<op>.cpp registers its ops itself:
//
//   static scalehp::OpDef make_softmax() { OpDef d; d.name = "softmax"; ...; return d; }
//   SCALEHP_REGISTER_OP(softmax, make_softmax());
//
// An OpDef carries everything the graph, both backends, `scalehp op`, the
// parity harness and `scalehp bench ops` need: the inputs and attributes, the
// shape inference, the plain Eigen reference (the source of truth) and the
// Vulkan implementation. Adding an op touches no shared file.
#include <cstdint>
#include <functional>
#include <map>
#include <random>
#include <string>
#include <vector>

#include "tensor.h"
#include "vk_memory.h"

namespace scalehp {

class Context;
class Sequence;

// Attributes as text (they come from the command line as KEY=VALUE); typed
// getters throw InputError naming the attribute.
class Attrs {
 public:
  Attrs() = default;
  Attrs(std::initializer_list<std::pair<const std::string, std::string>> kv) : kv_(kv) {}
  Attrs& set(const std::string& key, const std::string& value);
  Attrs& set(const std::string& key, const char* value) { return set(key, std::string(value)); }
  Attrs& set(const std::string& key, double value);
  Attrs& set(const std::string& key, int64_t value);
  Attrs& set(const std::string& key, int value) { return set(key, int64_t(value)); }
  bool has(const std::string& key) const { return kv_.count(key) != 0; }
  const std::string& str(const std::string& key) const;
  int64_t i(const std::string& key) const;
  double f(const std::string& key) const;
  // As the float32 a kernel takes: an InputError unless it is finite there ("eps=nan",
  // "scale=1e300" gave NaN or inf outputs on both backends).
  float f32(const std::string& key) const;
  // A float32 > 0, such as an eps: an InputError naming `op` otherwise (1e-50 is 0 there).
  float positive_f32(const std::string& op, const std::string& key) const;
  const std::map<std::string, std::string>& all() const { return kv_; }
  std::string to_string() const;  // "act=gelu eps=1e-05"

 private:
  std::map<std::string, std::string> kv_;
};

struct InputSpec {
  std::string name;   // "x"
  std::string shape;  // documentation: "M,K"
  DType dtype = DType::F32;
  bool optional = false;
};

struct AttrSpec {
  std::string name;
  std::string default_value;  // "" means required
  std::string doc;            // "none|relu|gelu"
};

// A tensor as a Vulkan implementation sees it.
struct DeviceTensor {
  Shape shape;
  DType dtype = DType::F32;
  BufferRange range;    // invalid for an absent optional input
  bool packed = false;  // a weight in the layout OpDef::pack produced
  bool present() const { return range.valid(); }
  int64_t numel() const { return scalehp::numel(shape); }
  int64_t dim(int i) const { return shape[i < 0 ? shape.size() + i : i]; }
};

struct VulkanArgs {
  Context& ctx;
  Sequence& seq;
  std::vector<DeviceTensor> in;
  std::vector<DeviceTensor> out;
  BufferRange scratch;  // OpDef::scratch_bytes of device memory, if asked
  const Attrs& attrs;
  std::string label;  // the node's name, for timings and errors
};

struct CpuArgs {
  std::vector<const HostTensor*> in;  // nullptr for an absent optional input
  std::vector<HostTensor*> out;       // allocated with the inferred shapes
  const Attrs& attrs;
};

// A shape set at which `scalehp bench ops` times the op.
struct BenchCase {
  std::string label;          // "1280px encoder tokens"
  std::vector<Shape> inputs;  // empty shape: leave the optional input out
  Attrs attrs;
  std::vector<std::string> weights;  // inputs that are model weights (constants)
};

struct OpDef {
  std::string name;
  std::string summary;
  std::vector<InputSpec> inputs;
  std::vector<std::string> outputs = {"y"};
  std::vector<DType> output_dtypes;  // default: all float32
  std::vector<AttrSpec> attrs;
  // Output shapes from input shapes (an absent optional input has an empty
  // shape) and resolved attributes; throws InputError naming the bad input.
  std::function<std::vector<Shape>(const std::vector<Shape>& in, const Attrs& attrs)> infer;
  std::function<void(CpuArgs& a)> cpu;        // the Eigen reference
  std::function<void(VulkanArgs& a)> vulkan;  // records dispatches into a.seq
  // Optional:
  std::function<double(const std::vector<Shape>& in, const Attrs& attrs)> flops;
  std::function<uint64_t(const std::vector<Shape>& in, const Attrs& attrs)> scratch_bytes;
  // Overwrites inputs that must hold more than uniform [-1,1] noise (indices,
  // probabilities, level shapes, ...). Inputs arrive filled with that noise.
  std::function<void(std::vector<HostTensor>& in, const Attrs& attrs, std::mt19937& rng)> randomize;
  std::vector<BenchCase> bench;
  // Checks the values of input `input` (indices, level shapes) where the Vulkan implementation
  // reads them as given and the CPU reference checks them as it runs: called with every value
  // the host holds (a graph input as it is set, a weight as its node is added), with all the
  // node's input shapes. Throws InputError in the reference's words.
  std::function<void(size_t input, const HostTensor& value, const std::vector<Shape>& in, const Attrs& attrs)>
      check_value;
  // Rewrites a weight input once, at load time, into a layout that is faster
  // for the Vulkan implementation (e.g. transposed column panels), which then
  // sees DeviceTensor::packed for it. An empty result keeps the weight as is.
  // Inputs that are not weights arrive unpacked: the op must handle both.
  std::function<HostTensor(const Context& ctx, size_t input, const HostTensor& value, const Attrs& attrs)>
      pack;
  // The output is a contiguous run of input 0's elements: the element offset
  // where it starts, or -1 where it is not for these shapes. The Vulkan
  // backend then binds the output to those bytes instead of dispatching the
  // copy (VulkanOptions::views); the CPU backend still copies.
  std::function<int64_t(const std::vector<Shape>& in, const Attrs& attrs)> view;
  // The output is its inputs laid end to end (a concat of rows): per input,
  // the element offset where it lies in the output (-1: it does not; an absent
  // optional input's entry is ignored). The Vulkan backend then has each
  // input's producer write into the output's bytes and dispatches nothing,
  // where every input allows it (VulkanOptions::views).
  std::function<std::vector<int64_t>(const std::vector<Shape>& in, const Attrs& attrs)> joins;
};

bool register_op(OpDef def);
const OpDef* find_op(const std::string& name);
// The op or an InputError that lists the registered ones.
const OpDef& get_op(const std::string& name);
std::vector<const OpDef*> all_ops();  // sorted by name

// The row groups of ops that run consecutive row blocks with their own
// weights (linear_groups, layernorm): attribute text "2,42,42" -> {2, 42, 42},
// 1 to 4 positive counts; InputError naming `op` otherwise.
std::vector<int64_t> parse_row_groups(const std::string& op, const std::string& text);

// The shapes of an op's inputs, an empty shape for an absent optional one.
std::vector<Shape> input_shapes(const CpuArgs& a);
std::vector<Shape> input_shapes(const VulkanArgs& a);

// Fills defaults, rejects unknown or missing attributes (InputError).
Attrs resolve_attrs(const OpDef& def, const Attrs& given);
// Checks the number of inputs, required inputs and dtypes, then infers.
std::vector<Shape> infer_shapes(const OpDef& def, const std::vector<Shape>& in,
                                const std::vector<DType>& dtypes, const Attrs& attrs);
// "linear: input w has shape [3,4], expected [N,K] = [5,4]"-style errors.
[[noreturn]] void shape_error(const OpDef& def, size_t input, const Shape& got, const std::string& expected);

// Uniform [-1,1] noise for float inputs (ints in [0,10)), then
// def.randomize; an empty shape of an optional input stays empty.
std::vector<HostTensor> random_inputs(const OpDef& def, const std::vector<Shape>& shapes, const Attrs& attrs,
                                      std::mt19937& rng);

// A row-block of a [rows, ...] device tensor: rows [r0, r0+n).
DeviceTensor row_slice(const DeviceTensor& t, int64_t r0, int64_t n);
// Largest row count (a multiple of `multiple`) whose slice of a tensor with
// `row_bytes` per row fits in one storage-buffer binding of this device.
int64_t rows_per_binding(const Context& ctx, int64_t row_bytes, int64_t multiple = 64);

// llvmpipe ends every loop of an invocation, silently, once the invocation has
// run 65535 loop iterations in all (gallivm's LP_MAX_TGSI_LOOP_ITERATIONS,
// docs/ENGINE.md). A kernel whose loops grow with a shape passes an upper
// bound of one invocation's iterations and the shape it comes from ("K=70001");
// on llvmpipe, past the limit, this throws an InputError naming `op` instead
// of letting the op return garbage. Elsewhere it does nothing.
constexpr double kLlvmpipeLoopLimit = 65535;
void check_loop_iterations(const Context& ctx, const std::string& op, double iterations,
                           const std::string& shape);

}  // namespace scalehp

#define SCALEHP_REGISTER_OP(ident, ...) \
  static const bool scalehp_op_registered_##ident = ::scalehp::register_op(__VA_ARGS__)
