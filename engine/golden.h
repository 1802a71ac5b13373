#pragma once
// A `ref.py golden` directory (tools/python/scalehp_ref/golden.py): the model
// file, image and intrinsics of one forward pass of the Python reference and
// its stage tensors, read in the engine's layouts so that they compare with
// Engine::tensor() element for element.
#include <nlohmann/json.hpp>
#include <optional>
#include <string>

#include "solver.h"
#include "tensor.h"

namespace scalehp {

class GoldenDir {
 public:
  // Reads DIR/golden.json; a missing or malformed index is an InputError.
  explicit GoldenDir(std::string dir);

  const std::string& dir() const { return dir_; }
  std::string model_path() const { return dir_ + "/model.safetensors"; }
  std::string image_path() const { return dir_ + "/image.png"; }
  const Intrinsics<double>& K() const { return K_; }
  // "float32", or "float64" for `golden --float64`: the float32 rounding of a
  // double-precision pass, the arbiter between two float32 backends.
  const std::string& precision() const { return precision_; }
  // golden.json's "config": the architecture its tensors are of (the scalehp.config of the
  // model they came from).
  const nlohmann::json& config() const { return config_; }

  // The reference's counterpart of the engine stage tensor `name`, in the
  // engine's layout: backbone maps as [H·W, C] tokens, hand tokens stream-major,
  // hand_j2d/j3d/scale from the last hand layer (j3d relative to each hand's
  // root, as the reference keeps it; compare root_relative() of the engine's).
  // nullopt when the directory holds no such file.
  std::optional<HostTensor> stage(const std::string& name) const;

 private:
  std::string dir_, precision_;
  nlohmann::json config_;
  Intrinsics<double> K_{};
  int hand_layers_ = 0;
};

// [K·21, 3] joints, each hand's root subtracted from its 21 rows.
HostTensor root_relative(const HostTensor& j3d);

}  // namespace scalehp
