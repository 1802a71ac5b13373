#pragma once
// The Vulkan backend: plans a Graph's memory and records it once.
//
// - Weights are uploaded once into a weights arena. A weight that an op
//   rewrites at load time (OpDef::pack) is uploaded only in that layout when
//   every node that reads it takes the packed form (identical packed copies
//   are shared); the original goes up only for a node that reads it as is.
//   read() of a weight returns the host copy. Graph inputs live in a
//   host-visible input arena.
// - Intermediates (and per-node scratch) are placed in one activation arena by
//   lifetime: two tensors share bytes only when their lifetimes (producer to
//   last consumer) do not intersect. Greedy by size, lowest fitting offset.
// - The whole graph is recorded into one Sequence (one command buffer, one
//   submit, barriers only on real dependencies); run() re-submits it, and
//   re-plans only when the graph's shapes changed.
// - Graphs that run one after another (the stages of a pipeline) can share
//   one activation arena (SharedActivations), sized to the largest of them.
#include <map>
#include <memory>
#include <vector>

#include "graph.h"
#include "vk_context.h"
#include "vk_memory.h"
#include "vk_sequence.h"

namespace scalehp {

class VulkanBackend;

// One activation arena for several graphs that never run at the same time.
// Every graph places its intermediates from offset 0, so the arena is as large
// as the largest graph's peak. Running one graph overwrites what the others
// left there: their intermediates in the overwritten bytes can no longer be
// read (read() says so) until they run again. Re-submitting a recording is
// still correct (a graph writes every intermediate before reading it); when
// the arena has to grow, it is reallocated and every graph re-records on its
// next run. Backends keep it alive (shared_ptr); it outlives none of them.
class SharedActivations {
 public:
  explicit SharedActivations(Context& ctx, std::string name = "shared activations")
      : ctx_(ctx), name_(std::move(name)) {}
  SharedActivations(const SharedActivations&) = delete;
  SharedActivations& operator=(const SharedActivations&) = delete;

  uint64_t size() const { return arena_ ? arena_->size() : 0; }
  // Incremented each time the arena is reallocated.
  uint64_t generation() const { return generation_; }

 private:
  friend class VulkanBackend;
  struct User {
    uint64_t overwritten_below = 0;  // bytes [0, this) were written by others since its last run
  };
  void attach(VulkanBackend* b) { users_[b] = User{}; }
  void detach(VulkanBackend* b) { users_.erase(b); }
  // Makes the arena at least `bytes` large; a reallocation makes every user
  // drop its recording and loses what they left there.
  Arena& reserve(uint64_t bytes);
  // `who` is about to write bytes [0, bytes).
  void use(VulkanBackend* who, uint64_t bytes);
  uint64_t overwritten_below(VulkanBackend* who) const { return users_.at(who).overwritten_below; }

  Context& ctx_;
  std::string name_;
  std::unique_ptr<Arena> arena_;
  uint64_t generation_ = 0;
  std::map<VulkanBackend*, User> users_;
};

struct VulkanOptions {
  bool keep_all = false;    // no memory reuse: every tensor stays readable
  bool timestamps = false;  // a timestamp after every dispatch
  // Place the activations in this arena instead of one of the graph's own
  // (ignored with keep_all, whose point is that everything stays readable).
  std::shared_ptr<SharedActivations> shared;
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
  // Fills this graph's activations with a 32-bit pattern (default: quiet NaN).
  void poison(uint32_t pattern = 0x7fc00000u);

  // Bytes of activation memory this graph needs (its part of a shared arena).
  uint64_t peak_activation_bytes() const { return peak_; }
  // Sum of the intermediates' sizes: what the arena would need without reuse.
  uint64_t total_activation_bytes() const { return total_; }
  // Device bytes of the weights arena (packed copies included, aligned).
  uint64_t weight_bytes() const { return weights_ ? weights_->used() : 0; }
  // Device bytes of the graph inputs' arena.
  uint64_t input_bytes() const { return inputs_ ? inputs_->size() : 0; }
  bool shares_activations() const { return shared_ != nullptr; }
  const Sequence& sequence() const { return *seq_; }
  size_t recordings() const { return recordings_; }
  // The device range of a tensor (tests check placement with it); invalid for
  // a weight that is on the device only in packed form.
  const BufferRange& range(TensorId t) const { return ranges_.at(size_t(t)); }
  // The device range of the packed copy node `node` reads as its input `input`.
  BufferRange packed_range(size_t node, size_t input) const;
  // Per dispatch: node label and milliseconds of the last run (timestamps on).
  std::vector<std::pair<std::string, double>> timings() const;

 private:
  void plan();
  // Points the activation ranges at the arena they live in now.
  void bind();
  void record();
  void submit();
  // The shared arena was reallocated: the recording refers to freed memory.
  void drop_recording() { seq_.reset(); }
  friend class SharedActivations;

  Context& ctx_;
  const Graph& graph_;
  VulkanOptions options_;
  std::unique_ptr<Arena> weights_, inputs_, activations_;  // activations_: unless shared
  std::shared_ptr<SharedActivations> shared_;
  Arena* act_ = nullptr;                                     // where the activations are
  uint64_t bound_generation_ = 0;                            // of shared_ when bound
  std::vector<BufferRange> ranges_;                          // by TensorId
  std::vector<BufferRange> scratch_;                         // by node
  struct Placed {
    int id;  // TensorId, or -(node+2) for a node's scratch
    uint64_t offset, bytes;
  };
  std::vector<Placed> placement_;  // the plan, to bind again after a reallocation
  std::map<std::pair<size_t, size_t>, BufferRange> packed_;  // (node, input) -> packed weight
  std::vector<bool> readable_;                               // by TensorId
  std::vector<bool> input_set_;
  std::unique_ptr<Sequence> seq_;
  uint64_t peak_ = 0, total_ = 0;
  uint64_t planned_version_ = ~uint64_t(0);
  size_t recordings_ = 0;
};

}  // namespace scalehp
