#pragma once
// The CPU backend: runs a Graph node by node with each op's Eigen reference.
// Every output is poisoned (NaN) before its node runs, so an element an op
// leaves unwritten shows.
//
// By default every tensor is kept, so any of them can be read back by name.
// With keep_all off, an intermediate's memory goes back to a pool after its
// last reader, and a later tensor it holds at most twice over takes it: the graph
// holds only the tensors live at once (the bytes stay allocated between runs,
// so no run faults fresh pages in). Inputs and kept tensors (graph outputs)
// stay readable; read() of a reused intermediate says so.
#include <map>
#include <vector>

#include "graph.h"

namespace scalehp {

struct CpuOptions {
  bool keep_all = true;
};

class CpuBackend : public Backend {
 public:
  // The graph is kept by reference and must outlive the backend: a temporary is refused.
  explicit CpuBackend(const Graph& graph, CpuOptions options = {});
  CpuBackend(Graph&&, CpuOptions = {}) = delete;
  void set_input(const std::string& name, const HostTensor& value) override;
  void run() override;
  HostTensor read(const std::string& name) override;
  // Whether read(name) gives a value now, rather than an Error.
  bool readable(const std::string& name) const;
  // Milliseconds each node took in the last run.
  const std::vector<double>& node_ms() const { return node_ms_; }
  // Bytes of the intermediates' storage, and their sum without reuse (both
  // after a run; equal with keep_all).
  uint64_t activation_bytes() const;
  uint64_t total_activation_bytes() const { return total_bytes_; }

 private:
  void plan();
  // Why read() of the tensor fails now, or "" when it gives a value.
  std::string unreadable(TensorId id) const;

  const Graph& graph_;
  CpuOptions options_;
  std::vector<HostTensor> values_;  // by TensorId; weights are read from the graph
  std::vector<bool> set_;
  std::vector<double> node_ms_;
  // Reuse: per node, the intermediates whose last reader it is; by capacity,
  // the storage not in use (a tensor takes the smallest that holds it, if
  // that is at most twice its size).
  std::vector<std::vector<TensorId>> release_after_;
  std::multimap<size_t, TensorBytes> pool_;
  std::vector<bool> released_;  // by TensorId: its bytes go to later tensors in every run
  uint64_t planned_version_ = ~uint64_t(0), total_bytes_ = 0;
  bool ran_ = false;
};

// Throws InputError unless `value` fits graph input `t`.
void check_input(const GraphTensor& t, const HostTensor& value);

// glibc gives freed blocks of a few hundred KiB and more back to the system
// and faults them in again at the next allocation; the op references'
// temporaries pay that every run (a quarter of an inference of the bundled
// model on a 2-core VM, where page faults are dear). This keeps such blocks
// in the process for reuse (mmap threshold 32 MiB, trim threshold 64 MiB),
// for the whole process. `scalehp` calls it at start; an application that
// embeds the CPU backend may. Returns false (and changes nothing) without glibc.
bool keep_freed_memory_for_reuse();

}  // namespace scalehp
