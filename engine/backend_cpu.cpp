#include "backend_cpu.h"

#include <chrono>
#include <cmath>
#if defined(__GLIBC__)
#include <malloc.h>
#endif

#include "error.h"

namespace scalehp {

bool keep_freed_memory_for_reuse() {
#if defined(__GLIBC__)
  // Setting either turns off glibc's dynamic thresholds, so set both.
  return mallopt(M_MMAP_THRESHOLD, 32 << 20) == 1 && mallopt(M_TRIM_THRESHOLD, 64 << 20) == 1;
#else
  return false;
#endif
}

void check_input(const GraphTensor& t, const HostTensor& value) {
  if (t.kind != GraphTensor::Input) throw InputError("tensor '" + t.name + "' is not a graph input");
  if (value.dtype != t.dtype)
    throw InputError("input " + t.name + " is " + dtype_name(value.dtype) + ", the graph expects " +
                     dtype_name(t.dtype));
  if (value.shape != t.shape)
    throw InputError("input " + t.name + " has shape " + shape_str(value.shape) + ", the graph expects " +
                     shape_str(t.shape) + " (Graph::reshape_input changes it)");
}

CpuBackend::CpuBackend(const Graph& graph, CpuOptions options) : graph_(graph), options_(options) {}

void CpuBackend::plan() {
  const auto& tensors = graph_.tensors();
  const auto& nodes = graph_.nodes();
  release_after_.assign(nodes.size(), {});
  total_bytes_ = 0;
  std::vector<int> last(tensors.size(), -1);
  for (size_t i = 0; i < nodes.size(); ++i) {
    for (TensorId t : nodes[i].inputs)
      if (t != kNoTensor) last[size_t(t)] = int(i);
    for (TensorId t : nodes[i].outputs)
      total_bytes_ += uint64_t(numel(tensors[size_t(t)].shape)) * dtype_size(tensors[size_t(t)].dtype);
  }
  released_.assign(tensors.size(), false);
  if (!options_.keep_all)
    for (size_t t = 0; t < tensors.size(); ++t)
      if (tensors[t].kind == GraphTensor::Intermediate && !tensors[t].kept && tensors[t].producer >= 0) {
        // An output no node reads goes back right after its own node.
        release_after_[size_t(last[t] >= 0 ? last[t] : tensors[t].producer)].push_back(TensorId(t));
        released_[t] = true;
      }
  planned_version_ = graph_.version();
}

uint64_t CpuBackend::activation_bytes() const {
  uint64_t n = 0;
  for (const auto& [capacity, free] : pool_) n += capacity;
  for (size_t t = 0; t < values_.size() && t < graph_.tensors().size(); ++t)
    if (graph_.tensors()[t].kind == GraphTensor::Intermediate) n += values_[t].bytes.capacity();
  return n;
}

void CpuBackend::set_input(const std::string& name, const HostTensor& value) {
  TensorId id = graph_.find(name);
  check_input(graph_.tensor(id), value);
  graph_.check_values(id, value);  // as the Vulkan backend does, before any node runs
  if (values_.size() < graph_.tensors().size())
    values_.resize(graph_.tensors().size()), set_.resize(values_.size());
  values_[size_t(id)] = value;
  set_[size_t(id)] = true;
}

void CpuBackend::run() {
  const auto& tensors = graph_.tensors();
  values_.resize(tensors.size());
  set_.resize(tensors.size());
  for (size_t i = 0; i < tensors.size(); ++i)
    if (tensors[i].kind == GraphTensor::Input && (!set_[i] || values_[i].shape != tensors[i].shape))
      throw InputError("input " + tensors[i].name + " " + shape_str(tensors[i].shape) + " is not set");
  if (planned_version_ != graph_.version()) plan();
  node_ms_.clear();
  for (size_t ni = 0; ni < graph_.nodes().size(); ++ni) {
    const GraphNode& n = graph_.nodes()[ni];
    auto t0 = std::chrono::steady_clock::now();
    std::vector<const HostTensor*> in;
    for (TensorId t : n.inputs) {
      if (t == kNoTensor)
        in.push_back(nullptr);
      else
        in.push_back(tensors[size_t(t)].kind == GraphTensor::Weight ? &tensors[size_t(t)].value
                                                                    : &values_[size_t(t)]);
    }
    std::vector<HostTensor*> out;
    for (TensorId t : n.outputs) {
      HostTensor& v = values_[size_t(t)];
      const GraphTensor& gt = tensors[size_t(t)];
      if (v.bytes.empty()) {  // storage from the pool
        const size_t need = size_t(numel(gt.shape)) * dtype_size(gt.dtype);
        auto it = pool_.lower_bound(need);
        if (need > 0 && it != pool_.end() && it->first / 2 <= need) {
          v.bytes = std::move(it->second);  // its capacity: resizing within it moves nothing
          pool_.erase(it);
          v.bytes.resize(need);
          v.shape = gt.shape, v.dtype = gt.dtype;
        }
      }
      // Poison: a reference that leaves an output element unwritten shows NaN
      // (a fresh int32 output is zeroed, one from the pool is not).
      // A default HostTensor has the 0-d shape and no bytes: compare the size too.
      if (v.shape != gt.shape || v.dtype != gt.dtype ||
          v.nbytes() != size_t(numel(gt.shape)) * dtype_size(gt.dtype))
        v = gt.dtype == DType::F32 ? HostTensor(gt.shape, gt.dtype, HostTensor::Uninitialized{})
                                   : HostTensor(gt.shape, gt.dtype);
      if (v.dtype == DType::F32) v.fill(std::nanf(""));
      out.push_back(&v);
    }
    CpuArgs args{in, out, n.attrs};
    n.op->cpu(args);
    for (TensorId t : release_after_[ni]) {
      HostTensor& v = values_[size_t(t)];
      if (v.bytes.capacity() > 0) pool_.emplace(v.bytes.capacity(), std::move(v.bytes));
      v = HostTensor();
    }
    node_ms_.push_back(
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
  }
  ran_ = true;
}

std::string CpuBackend::unreadable(TensorId id) const {
  const GraphTensor& t = graph_.tensor(id);
  if (t.kind == GraphTensor::Weight) return "";
  if (size_t(id) >= values_.size() || (t.kind == GraphTensor::Input ? !set_[size_t(id)] : !ran_))
    return "tensor '" + t.name + "' has no value yet (run the graph first)";
  if (size_t(id) < released_.size() && released_[size_t(id)])
    return "tensor '" + t.name +
           "' is an intermediate whose memory a later tensor reused; keep_all keeps every tensor readable";
  return "";
}

bool CpuBackend::readable(const std::string& name) const {
  return graph_.has(name) && unreadable(graph_.find(name)).empty();
}

HostTensor CpuBackend::read(const std::string& name) {
  const TensorId id = graph_.find(name);
  const GraphTensor& t = graph_.tensor(id);
  if (t.kind == GraphTensor::Weight) return t.value;
  if (const std::string why = unreadable(id); !why.empty()) throw Error(why);
  return values_[size_t(id)];
}

}  // namespace scalehp
