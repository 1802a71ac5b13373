#pragma once
// The Vulkan backend: plans a Graph's memory and records it once.
//
// - Weights are uploaded once into a weights arena; graph inputs live in a
//   host-visible input arena.
// - Intermediates (and per-node scratch) are placed in one activation arena by
//   lifetime: two tensors share bytes only when their lifetimes (producer to
//   last consumer) do not intersect. Greedy by size, lowest fitting offset.
// - The whole graph is recorded into one Sequence (one command buffer, one
//   submit, barriers only on real dependencies); run() re-submits it, and
//   re-plans only when the graph's shapes changed.
#include <map>
#include <memory>
#include <vector>

#include "graph.h"
#include "vk_context.h"
#include "vk_memory.h"
#include "vk_sequence.h"

namespace scalehp {

struct VulkanOptions {
  bool keep_all = false;    // no memory reuse: every tensor stays readable
  bool timestamps = false;  // a timestamp after every dispatch
};

class VulkanBackend : public Backend {
 public:
  VulkanBackend(Context& ctx, const Graph& graph, VulkanOptions options = {});
  ~VulkanBackend() override;

  void set_input(const std::string& name, const HostTensor& value) override;
  void run() override;
  // Intermediates can be read when their bytes were not reused after them
  // (graph outputs, keep_all, or luck); otherwise an Error says so.
  HostTensor read(const std::string& name) override;

  // Plans and records now (run() does it when needed).
  void prepare();
  // prepare(), then one submit whatever the inputs hold: lavapipe compiles
  // each pipeline at its first dispatch, so this moves that cost to load time.
  void warm();
  // Fills the activation arena with a 32-bit pattern (default: quiet NaN).
  void poison(uint32_t pattern = 0x7fc00000u);

  uint64_t peak_activation_bytes() const { return peak_; }
  // Sum of the intermediates' sizes: what the arena would need without reuse.
  uint64_t total_activation_bytes() const { return total_; }
  uint64_t weight_bytes() const { return weights_ ? weights_->used() : 0; }
  const Sequence& sequence() const { return *seq_; }
  size_t recordings() const { return recordings_; }
  // The device range of a tensor (tests check placement with it).
  const BufferRange& range(TensorId t) const { return ranges_.at(size_t(t)); }
  // Per dispatch: node label and milliseconds of the last run (timestamps on).
  std::vector<std::pair<std::string, double>> timings() const;

 private:
  void plan();
  void record();

  Context& ctx_;
  const Graph& graph_;
  VulkanOptions options_;
  std::unique_ptr<Arena> weights_, inputs_, activations_;
  std::vector<BufferRange> ranges_;                          // by TensorId
  std::vector<BufferRange> scratch_;                         // by node
  std::map<std::pair<size_t, size_t>, BufferRange> packed_;  // (node, input) -> packed weight
  std::vector<bool> readable_;                               // by TensorId
  std::vector<bool> input_set_;
  std::unique_ptr<Sequence> seq_;
  uint64_t peak_ = 0, total_ = 0;
  uint64_t planned_version_ = ~uint64_t(0);
  size_t recordings_ = 0;
};

}  // namespace scalehp
