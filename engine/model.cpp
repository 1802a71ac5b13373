#include "model.h"

#include <cstring>

#include "detector.h"
#include "error.h"
#include "hand_decoder.h"

namespace scalehp {

std::shared_ptr<Model> Model::load(const std::string& path) { return from_file(ModelFile::open(path)); }

std::shared_ptr<Model> Model::from_file(ModelFile file) {
  const std::string& format = file.metadata("scalehp.format");
  if (format != "1")
    throw InputError(file.label() + ": scalehp.format is '" + format + "', this engine reads format 1");
  ModelConfig config = parse_model_config(file.metadata("scalehp.config"), file.label());
  std::shared_ptr<Model> m(new Model(std::move(file), std::move(config)));
  // Building the graphs at one nominal size touches every tensor the
  // architecture has, with the shape it needs.
  const int L = m->config_.long_edge;
  const DetectorLevels levels = detector_levels(m->config_, L, L);
  { Graph g = build_encoder_graph(*m, levels); }
  { Graph g = build_decoder_graph(*m, levels); }
  { Graph g = build_hand_decoder_graph(*m, levels, 1); }
  m->check_all_used();
  return m;
}

HostTensor Model::weight(const std::string& name, const Shape& shape) const {
  HostTensor t(shape, DType::F32, HostTensor::Uninitialized{});
  file_.floats_into(name, shape, t.f32());  // checks the shape before writing
  mark_used(name);
  return t;
}

std::vector<int64_t> Model::ints(const std::string& name, const Shape& shape) const {
  std::vector<int64_t> v = file_.ints(name, shape);
  mark_used(name);
  return v;
}

std::vector<int64_t> Model::bools(const std::string& name, const Shape& shape) const {
  std::vector<int64_t> v = file_.bools(name, shape);
  mark_used(name);
  return v;
}

void Model::mark_used(const std::string& name) const {
  std::lock_guard<std::mutex> lock(mutex_);
  used_.insert(name);
}

uint64_t Model::weight_bytes() const {
  uint64_t n = 0;
  for (const std::string& name : file_.names()) {
    const TensorInfo& t = file_.info(name);
    if (t.dtype == StoredDType::F32 || t.dtype == StoredDType::F16 || t.dtype == StoredDType::BF16)
      n += uint64_t(t.numel()) * 4;
  }
  return n;
}

void Model::check_all_used() const {
  for (const std::string& name : file_.names())
    if (!used_.count(name))
      throw InputError(file_.label() + ": tensor " + name + " is not part of the architecture in scalehp.config (" +
                       "a model file of another configuration?)");
}

}  // namespace scalehp
