#pragma once
// The CPU backend: runs a Graph node by node with each op's Eigen reference.
// Every tensor is kept, so any of them can be read back by name.
#include <vector>

#include "graph.h"

namespace scalehp {

class CpuBackend : public Backend {
 public:
  explicit CpuBackend(const Graph& graph);
  void set_input(const std::string& name, const HostTensor& value) override;
  void run() override;
  HostTensor read(const std::string& name) override;
  // Milliseconds each node took in the last run.
  const std::vector<double>& node_ms() const { return node_ms_; }

 private:
  const Graph& graph_;
  std::vector<HostTensor> values_;  // by TensorId; weights are read from the graph
  std::vector<bool> set_;
  std::vector<double> node_ms_;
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
