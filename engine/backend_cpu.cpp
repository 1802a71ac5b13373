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

CpuBackend::CpuBackend(const Graph& graph) : graph_(graph) {}

void CpuBackend::set_input(const std::string& name, const HostTensor& value) {
  TensorId id = graph_.find(name);
  check_input(graph_.tensor(id), value);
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
  node_ms_.clear();
  for (const GraphNode& n : graph_.nodes()) {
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
      if (v.shape != tensors[size_t(t)].shape || v.dtype != tensors[size_t(t)].dtype)
        v = HostTensor(tensors[size_t(t)].shape, tensors[size_t(t)].dtype);
      // Poison: a reference that leaves an output element unwritten shows NaN.
      if (v.dtype == DType::F32) v.fill(std::nanf(""));
      out.push_back(&v);
    }
    CpuArgs args{in, out, n.attrs};
    n.op->cpu(args);
    node_ms_.push_back(
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
  }
  ran_ = true;
}

HostTensor CpuBackend::read(const std::string& name) {
  TensorId id = graph_.find(name);
  const GraphTensor& t = graph_.tensor(id);
  if (t.kind == GraphTensor::Weight) return t.value;
  if (size_t(id) >= values_.size() || (t.kind == GraphTensor::Input ? !set_[size_t(id)] : !ran_))
    throw Error("tensor '" + name + "' has no value yet (run the graph first)");
  return values_[size_t(id)];
}

}  // namespace scalehp
