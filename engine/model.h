#pragma once
// A ScaleHP model file, opened and checked (SPEC §8): the config from the
// `scalehp.config` metadata, and the weights by their checkpoint names.
//
// Model::load builds every graph once at a nominal input size, which asks for
// every tensor the architecture needs by name and shape; a missing tensor, a
// wrong shape or dtype, a NaN, or a tensor the architecture does not use is
// an InputError naming the file and the tensor.
#include <memory>
#include <mutex>
#include <set>
#include <string>
#include <vector>

#include "model_config.h"
#include "model_file.h"
#include "tensor.h"

namespace scalehp {

class Model {
 public:
  static std::shared_ptr<Model> load(const std::string& path);
  static std::shared_ptr<Model> from_file(ModelFile file);

  const ModelConfig& config() const { return config_; }
  const std::string& label() const { return file_.label(); }
  // The file's scalehp.config as written.
  const std::string& config_text() const { return file_.metadata("scalehp.config"); }

  // The float tensor `name`, checked to have exactly `shape` (F16/BF16 widened).
  HostTensor weight(const std::string& name, const Shape& shape) const;
  // An integer tensor (I32 or I64), checked to have exactly `shape`.
  std::vector<int64_t> ints(const std::string& name, const Shape& shape) const;
  // A BOOL tensor as 0/1, checked to have exactly `shape`.
  std::vector<int64_t> bools(const std::string& name, const Shape& shape) const;
  // Bytes of all float weights as float32 (what a backend uploads).
  uint64_t weight_bytes() const;

 private:
  Model(ModelFile file, ModelConfig config) : file_(std::move(file)), config_(std::move(config)) {}
  // Notes that a graph asked for tensor `name` (check_all_used).
  void mark_used(const std::string& name) const;
  // Throws for the first tensor of the file that no graph asked for.
  void check_all_used() const;

  ModelFile file_;
  ModelConfig config_;
  mutable std::mutex mutex_;
  mutable std::set<std::string> used_;
};

}  // namespace scalehp
