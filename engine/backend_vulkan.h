#pragma once
// The Vulkan backend: plans a Graph's memory and records it once.
//
// - Weights are uploaded once into a weight store. A weight that an op
//   rewrites at load time (OpDef::pack) is uploaded only in that layout when
//   every node that reads it takes the packed form (identical packed copies
//   are shared); the original goes up only for a node that reads it as is.
//   read() of a weight returns the host copy. Graph inputs live in a
//   host-visible input arena.
// - Graphs built from one model (the stages of a pipeline, one graph per
//   batch size) can share one weight store (SharedWeights): a weight that
//   several of them read is on the device once.
// - A view op's output (OpDef::view) names its input's bytes, and the parts of
//   a concat (OpDef::joins) are written in place in its output: no copy runs,
//   and the bytes live from the first writer to the last reader of any alias.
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

// Device weights for several graphs: a weight goes up once however many graphs
// read it. A weight is known by its name, its layout (as is, or the packed form
// an op made of it) and its bytes (shape, dtype and a 64-bit FNV-1a hash of
// them), so two graphs that read the same model weight find one copy, and a
// different tensor under the same name gets its own. The weights a graph adds
// go up together in one arena of their own (a chunk); a chunk is freed when the
// last graph that reads any weight in it is destroyed. Backends keep the store
// alive (shared_ptr); weights never move, so no recording is ever invalidated.
class SharedWeights {
 public:
  explicit SharedWeights(Context& ctx, std::string name = "weights") : ctx_(ctx), name_(std::move(name)) {}
  SharedWeights(const SharedWeights&) = delete;
  SharedWeights& operator=(const SharedWeights&) = delete;

  // Device bytes of the weights on the device now (aligned, packed copies included).
  uint64_t bytes() const;
  // Distinct weights (originals and packed copies) on the device now.
  size_t count() const { return entries_.size(); }
  // Weights uploaded since the store was made (a re-upload after a free counts again).
  size_t uploads() const { return uploads_; }

 private:
  friend class VulkanBackend;
  struct Key {
    std::string name;
    bool packed;
    Shape shape;
    DType dtype;
    uint64_t nbytes, hash;
    bool operator<(const Key& o) const;
  };
  struct Entry {
    size_t chunk;
    BufferRange range;
    uint64_t footprint;
  };
  struct Chunk {
    std::unique_ptr<Arena> arena;
    size_t users = 0;  // backends that read a weight in it
    std::vector<Key> keys;
  };
  static Key key(const std::string& name, bool packed, const HostTensor& value);
  // The device ranges of `values` (keys[i] names values[i]); the ones not on
  // the device yet go up now in one new chunk. `user_chunks` gets the chunks
  // the caller now holds (release them with release()).
  std::vector<Entry> acquire(const std::vector<Key>& keys, const std::vector<const HostTensor*>& values,
                             std::vector<size_t>* user_chunks);
  void release(const std::vector<size_t>& chunks);

  Context& ctx_;
  std::string name_;
  std::map<Key, Entry> entries_;
  std::map<size_t, Chunk> chunks_;
  size_t next_chunk_ = 0, uploads_ = 0;
};

struct VulkanOptions {
  bool keep_all = false;    // no memory reuse: every tensor stays readable
  bool timestamps = false;  // a timestamp after every dispatch
  // Bind the output of a view op (OpDef::view: reshape, a slice of rows) to
  // its input's bytes instead of copying, where the offset keeps the binding
  // alignment and the input is an intermediate or a graph input; and place the
  // parts of a concat of rows (OpDef::joins) in its output, where every part
  // is an intermediate at an aligned offset, so that it copies nothing. Off:
  // every op dispatches its own kernel (the op tests check those kernels).
  bool views = true;
  // Check each input as it is set with the OpDef::check_value of the nodes that read it
  // (indices in range, level shapes that fit). Off: the kernels' own guards alone, which
  // their tests check.
  bool check_values = true;
  // Place the activations in this arena instead of one of the graph's own
  // (ignored with keep_all, whose point is that everything stays readable).
  std::shared_ptr<SharedActivations> shared;
  // Take the weights from this store (uploading only those it lacks) instead
  // of a store of the graph's own.
  std::shared_ptr<SharedWeights> weights;
};

class VulkanBackend : public Backend {
 public:
  // The graph is kept by reference and must outlive the backend: a temporary is refused.
  VulkanBackend(Context& ctx, const Graph& graph, VulkanOptions options = {});
  VulkanBackend(Context&, Graph&&, VulkanOptions = {}) = delete;
  ~VulkanBackend() override;

  void set_input(const std::string& name, const HostTensor& value) override;
  void run() override;
  // Intermediates can be read when their bytes were not reused after them
  // (graph outputs, keep_all, or luck); otherwise an Error says so.
  HostTensor read(const std::string& name) override;
  // Whether read(name) gives a value now, rather than an Error.
  bool readable(const std::string& name) const;

  // Plans and records now (run() does it when needed).
  void prepare();
  // prepare(), then one submit whatever the inputs hold: lavapipe compiles
  // each pipeline at its first dispatch, so this moves that cost to load time.
  void warm();
  // Fills this graph's activations with a 32-bit pattern (default: quiet NaN).
  void poison(uint32_t pattern = 0x7fc00000u);
  // Where a run wrote outside every tensor (with its padding to 16 bytes, which a last vec4
  // store may fill) and scratch of this graph's own activation arenas since poison(pattern): the first such
  // word, with the tensor it lies past ("byte 4096 of activation arena 0 holds 0x3f800000, 0 bytes past the
  // end of tensor 'out' [3,4]"), or "" where each still holds the pattern (and always with a shared arena,
  // which other graphs write). The op tests check it after every run: a kernel writing past its output.
  std::string stray_writes(uint32_t pattern) const;

  // Bytes of activation memory this graph needs (its part of a shared arena).
  uint64_t peak_activation_bytes() const { return peak_; }
  // Arenas the activations take (unless shared): more than one where they
  // exceed maxMemoryAllocationSize, each at most that.
  size_t activation_arenas() const { return activations_.size(); }
  // Dispatches in the recording (0 before the first run).
  size_t dispatch_count() const { return seq_ ? seq_->dispatch_count() : 0; }
  // Sum of the intermediates' sizes: what the arena would need without reuse.
  uint64_t total_activation_bytes() const { return total_; }
  // Device bytes of the weights this graph reads (packed copies included,
  // aligned), whether it uploaded them or found them in a shared store.
  uint64_t weight_bytes() const { return weight_bytes_; }
  // The part of weight_bytes() this graph uploaded (the rest was on the device).
  uint64_t uploaded_weight_bytes() const { return uploaded_weight_bytes_; }
  const SharedWeights& weight_store() const { return *weights_; }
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
  // Why read() of the tensor fails now, or "" when it gives a value.
  std::string unreadable(TensorId id) const;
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
  std::shared_ptr<SharedWeights> weights_;                 // shared, or the graph's own
  std::vector<size_t> weight_chunks_;                      // the chunks of weights_ it holds
  uint64_t weight_bytes_ = 0, uploaded_weight_bytes_ = 0;
  std::unique_ptr<Arena> inputs_;
  std::vector<std::unique_ptr<Arena>> activations_;  // unless shared: one per segment
  uint64_t segment_ = 0;                             // their size (0: one arena, any size)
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
  struct ViewOf {
    TensorId root = -1;   // the tensor whose bytes it names (itself no alias)
    uint64_t offset = 0;  // bytes from the root's start
  };
  std::vector<ViewOf> view_of_;  // by TensorId: views and concat parts
  std::vector<bool> view_node_;  // by node: records no dispatch (a view, or a concat of parts in place)
  std::vector<bool> input_set_;
  std::unique_ptr<Sequence> seq_;
  uint64_t peak_ = 0, total_ = 0;
  uint64_t planned_version_ = ~uint64_t(0);
  size_t recordings_ = 0;
};

}  // namespace scalehp
