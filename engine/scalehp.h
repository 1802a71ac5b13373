#pragma once
// The embeddable ScaleHP engine: load a model once, run many images.
//
//   #include "scalehp.h"
//   auto model = scalehp::Model::load("models/scalehp-small.safetensors");
//   scalehp::Engine engine(model, {"auto"});            // or "vulkan", "cpu"
//   scalehp::RgbImage image = scalehp::load_image("hand.jpg");
//   std::vector<scalehp::HandResult> hands = engine.run(image, {fx, fy, cx, cy});
//
// The pipeline of SPEC §1: preprocess → encoder graph → top-k (CPU) →
// decoder graph → score filter + NMS (CPU) → hand-decoder graph batched over
// the K kept hands → the analytic metric solver (CPU, Eigen, double).
// Graphs are built per input size and per K and reused while those repeat.
// An Engine serves one call at a time; use one per thread (they can share a
// Model). A run, or a tensor read, begun while another thread's run is under
// way on the same Engine throws Error instead of racing it.
#include <array>
#include <atomic>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "detector.h"
#include "error.h"  // InputError (bad input) and Error, which the engine throws
#include "hand_result.h"
#include "image.h"
#include "model.h"

namespace scalehp {

class Context;
class Backend;
class SharedActivations;
class SharedWeights;

struct EngineOptions {
  // "vulkan", "cpu", or "auto": a Vulkan GPU when there is one, else the CPU
  // backend (also when the only Vulkan device is a CPU implementation such as
  // llvmpipe, which the CPU backend outruns). Under auto, a device asked for
  // (`device`, else $SCALEHP_DEVICE) is taken, whatever its kind.
  std::string backend = "auto";
  std::string device;        // Vulkan device index or name substring (default: $SCALEHP_DEVICE, else best)
  // No activation reuse, so every tensor can be read (parity). Without it the
  // stages' graphs share one activation arena on Vulkan, and on the CPU
  // backend each graph's intermediates share memory by lifetime; tensor()
  // serves the stage outputs (and the earlier stages' outputs from the host
  // copies the pipeline took of them), not every intermediate.
  bool keep_all = false;
  bool timestamps = false;   // Vulkan: time every dispatch (bench)
  double box_threshold = -1;  // score threshold of the filter; < 0: the model's box_threshold
  // Refuse a run whose stage outputs are not finite (InputError naming the
  // tensor). `scalehp parity` turns it off, to show where each backend's
  // values stop being finite instead of stopping at the first.
  bool check_finite = true;
};

// Milliseconds of the stages of the last run. The backbone/encoder split and
// the per-node times come from the backends' own timers.
struct StageTimes {
  double preprocess = 0, encoder_graph = 0, query_selection = 0, decoder = 0, filter = 0, hand_decoder = 0,
         solver = 0;
  double backbone = 0;  // the part of encoder_graph spent in the backbone and input projection
  double total() const {
    return preprocess + encoder_graph + query_selection + decoder + filter + hand_decoder + solver;
  }
};

class Engine {
 public:
  explicit Engine(std::shared_ptr<const Model> model, const EngineOptions& options = {});
  ~Engine();
  Engine(const Engine&) = delete;
  Engine& operator=(const Engine&) = delete;

  // SPEC §1 for one image: every detected hand, best score first (empty when
  // there is none). Throws InputError for bad intrinsics.
  std::vector<HandResult> run(const RgbImage& image, const Intrinsics<double>& K);
  // The same from preprocess(image, model().config().long_edge) of an image of
  // `width`×`height`; InputError for an input of another size.
  std::vector<HandResult> run(const NetworkInput& input, int width, int height, const Intrinsics<double>& K);
  // Evaluation only (`scalehp eval --oracle-boxes`, the reference's oracle_boxes):
  // in place of the score filter and NMS, each box (x0, y0, x1, y1 in the
  // image's pixels) takes the query whose final box overlaps it most, so the
  // result holds one hand per box, in the boxes' order (two boxes may take the
  // same query). It isolates the hand decoder from the detector's misses.
  std::vector<HandResult> run_with_boxes(const RgbImage& image, const Intrinsics<double>& K,
                                         const std::vector<std::array<double, 4>>& boxes);

  // Parity only (`scalehp parity`): the two CPU steps take these results
  // instead of computing their own: `topk`, the decoder's Q token indices, and
  // `kept`, the query indices of the hands, so that every later stage runs on
  // the same inputs as another engine's run. The engine's own choices are then
  // the tensors "own_topk_indices" and "own_kept_indices". Throws InputError
  // for a wrong count or an index out of range.
  struct Selections {
    std::vector<int> topk, kept;
  };
  std::vector<HandResult> run_with_selections(const RgbImage& image, const Intrinsics<double>& K,
                                              const Selections& selections);

  // Builds the graphs for a network input of `input_h`×`input_w` and a hand
  // decoder batched over K hands now (run() builds them when first needed), and
  // on Vulkan allocates their memory and records them, compiling the pipelines,
  // so that the first run() of that size is as fast as the next.
  void build_graphs(int input_h, int input_w, int K);

  const Model& model() const { return *model_; }
  bool on_vulkan() const { return ctx_ != nullptr; }
  // "cpu (Eigen; asked for)" or "vulkan (device name, driver; asked for)": the backend, and
  // why it was taken ("asked for", or under auto the reason auto chose it).
  const std::string& description() const { return description_; }
  Context* context() { return ctx_.get(); }

  const StageTimes& times() const { return times_; }
  // Where the last run spent its time, as {stage, node label, ms}: on the CPU
  // backend every node (its wall time); on Vulkan with EngineOptions::
  // timestamps every dispatch (ms from the previous timestamp), else nothing.
  struct NodeTime {
    std::string stage, label;
    double ms;
  };
  std::vector<NodeTime> node_times() const;
  // Every tensor of the last run by name (golden-file names for the stage
  // outputs); "topk_indices" and "kept_indices" are the CPU steps' results.
  // InputError for a name the run has not; Error for an intermediate whose memory
  // was reused (without keep_all).
  HostTensor tensor(const std::string& name);
  // Whether tensor(name) gives a value now.
  bool has_tensor(const std::string& name) const;
  // The names of the pipeline's stage outputs, in order (the hand decoder's once a run found a
  // hand). Without keep_all a later stage reuses the memory of some (the backbone maps, the
  // encoder's input and output): has_tensor() says which the last run's tensor() gives.
  std::vector<std::string> stage_tensor_names() const;
  // Device memory of the built graphs (Vulkan only): the weights on the device
  // (each once, however many graphs read it; packed copies included), the activation arenas (one shared arena, or one
  // per graph with keep_all), the graph inputs' arenas; and each stage
  // graph's own activation peak ("encoder", "decoder", "hand_decoder K=3").
  uint64_t device_weight_bytes() const;
  uint64_t device_activation_bytes() const;
  uint64_t device_input_bytes() const;
  std::vector<std::pair<std::string, uint64_t>> stage_activation_bytes() const;
  // Per stage graph: the device bytes of the weights it reads, and the part of
  // them it uploaded (the rest was already on the device for another graph).
  std::vector<std::pair<std::string, uint64_t>> stage_weight_bytes() const;
  std::vector<std::pair<std::string, uint64_t>> stage_uploaded_weight_bytes() const;
  uint64_t largest_stage_activation_bytes() const;
  // CPU backend, per stage graph: the bytes its intermediates hold after the
  // last run, and what they would hold without memory reuse.
  std::vector<std::pair<std::string, std::pair<uint64_t, uint64_t>>> cpu_activation_bytes() const;
  // Per stage graph on Vulkan: the dispatches of its recording (each stage is one
  // submit), the figure a per-dispatch cost multiplies.
  std::vector<std::pair<std::string, size_t>> stage_dispatches() const;

 private:
  struct Stage;
  Stage& stage(std::unique_ptr<Stage>& slot, Graph graph);
  void prepare(int h, int w);
  Stage& hand_stage(int K);
  std::vector<HandResult> run_image(const RgbImage& image, const Intrinsics<double>& K,
                                    const std::vector<std::array<double, 4>>* oracle_boxes,
                                    const Selections* selections = nullptr);
  std::vector<HandResult> run_pipeline(const NetworkInput& input, int width, int height,
                                       const Intrinsics<double>& K,
                                       const std::vector<std::array<double, 4>>* oracle_boxes,
                                       const Selections* selections = nullptr, double preprocess_ms = 0);
  std::vector<std::pair<std::string, const Stage*>> stages() const;

  std::shared_ptr<const Model> model_;
  EngineOptions options_;
  std::unique_ptr<Context> ctx_;
  std::shared_ptr<SharedActivations> shared_;  // the stages' activation arena (Vulkan, no keep_all)
  std::shared_ptr<SharedWeights> weights_;     // the stages' weights, each on the device once (Vulkan)
  std::string description_;
  DetectorLevels levels_;
  std::unique_ptr<Stage> encoder_, decoder_;
  std::map<int, std::unique_ptr<Stage>> hands_;
  int last_K_ = 0;
  HostTensor proposals_;                    // encoder_proposals(levels_)
  std::map<std::string, HostTensor> host_;  // results of the CPU steps
  StageTimes times_;
  std::atomic<bool> running_{false};  // a run is under way (the guard of the one-call-at-a-time rule)
};

// What an Engine of EngineOptions{backend, device} runs on, resolved without building
// anything: the backend ("auto" resolved), the Vulkan device to ask for ("" for the
// default one, or SCALEHP_DEVICE's), and a one-line reason. Throws InputError for a backend
// other than vulkan, cpu or auto, and when "vulkan" is asked for and no Vulkan device exists.
struct BackendChoice {
  bool vulkan = false;
  std::string device;  // with vulkan: "" for the default device
  std::string reason;
};
BackendChoice choose_backend(const std::string& backend, const std::string& device);

}  // namespace scalehp
