#include "scalehp.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <utility>

#include "backend_cpu.h"
#include "backend_vulkan.h"
#include "detection_filter.h"
#include "error.h"
#include "hand_decoder.h"
#include "metrics.h"
#include "number_text.h"
#include "solver.h"
#include "topk.h"
#include "vk_context.h"

namespace scalehp {
namespace {

const char* const kBusy =
    "this Engine is running an image on another thread; an Engine serves one call at a time "
    "(use one Engine per thread: they can share a Model)";

using Clock = std::chrono::steady_clock;
double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}

float sigmoid(float x) { return 1.f / (1.f + std::exp(-x)); }

// Finite weights can still overflow float32 on some input. A NaN score fails
// every threshold, so an overflowed stage would end in "0 hands" as if the
// image held none; a NaN joint would end in a degenerate solve. Refused here,
// at the first stage output that is not finite, with the tensor that shows it.
// With inf_marks_invalid, +inf passes: enc_selected_coord_unsig holds it by design at
// the proposals outside the image (as the reference marks them), whose box is
// sigmoid(+inf) = 1.
void require_finite(const HostTensor& t, const std::string& name, bool inf_marks_invalid) {
  if (t.dtype != DType::F32) return;
  const float* v = t.f32();
  for (int64_t i = 0; i < t.numel(); ++i)
    if (!std::isfinite(v[i]) && !(inf_marks_invalid && v[i] == INFINITY))
      throw InputError("the model's " + name + " holds " + (std::isnan(v[i]) ? "NaN" : "an infinity") +
                       " at flat index " + std::to_string(i) +
                       ": its arithmetic overflows float32 on this input (a corrupt or diverged model file?"
                       " `scalehp parity` shows where on each backend)");
}

// Indices as the int32 tensor the CPU steps' results are read back as.
HostTensor index_tensor(const std::vector<int>& v) {
  HostTensor t({int64_t(v.size())}, DType::I32);
  std::copy(v.begin(), v.end(), t.i32());
  return t;
}

bool is_backbone_node(const std::string& name) {
  return name.rfind("backbone", 0) == 0 || name.rfind("input_proj", 0) == 0 || name.rfind("enc_src", 0) == 0;
}

}  // namespace

BackendChoice choose_backend(const std::string& backend, const std::string& device) {
  if (backend == "cpu") return {false, "", "asked for"};
  if (backend != "vulkan" && backend != "auto")
    throw InputError("the backend must be vulkan, cpu or auto, got '" + backend + "'");
  std::vector<DeviceInfo> devices;
  std::string failure;
  try {
    devices = list_devices();
  } catch (const std::exception& e) {
    failure = e.what();
  }
  if (devices.empty()) {
    const std::string why = "no Vulkan device" + (failure.empty() ? std::string() : " (" + failure + ")");
    if (backend == "vulkan") throw InputError(why + "; run with --backend cpu");
    return {false, "", why + ", using the CPU backend"};
  }
  if (backend == "vulkan") return {true, device, "asked for"};
  // A device picked by name or index, through the option or the environment, is the one used,
  // a CPU implementation too: auto chooses only among devices nobody asked for.
  const char* env = std::getenv("SCALEHP_DEVICE");
  if (!device.empty() || (env && *env))
    return {true, device.empty() ? std::string(env) : device,
            device.empty() ? "SCALEHP_DEVICE='" + std::string(env) + "' asked for"
                           : "device '" + device + "' asked for"};
  for (const DeviceInfo& d : devices)
    if (d.type != "cpu" && d.unusable.empty())
      return {true, std::to_string(d.index), "auto: a " + d.type + " GPU"};
  for (const DeviceInfo& d : devices)
    if (d.type != "cpu")
      return {false, "",
              "auto: the " + d.type + " GPU " + d.name + " cannot run the engine (" + d.unusable +
                  "), using the CPU backend"};
  return {false, "",
          "auto: the only Vulkan device (" + devices[0].name +
              ") is a CPU implementation, and the CPU backend is faster there"};
}

struct Engine::Stage {
  Graph graph;
  std::unique_ptr<Backend> backend;
  CpuBackend* cpu = nullptr;
  VulkanBackend* vulkan = nullptr;
};

Engine::Engine(std::shared_ptr<const Model> model, const EngineOptions& options)
    : model_(std::move(model)), options_(options) {
  if (!model_) throw InputError("Engine: no model (Model::load gives one)");
  // < 0 selects the model's own threshold; a score is a sigmoid, so 1 or more keeps nothing.
  if (std::isnan(options.box_threshold) || options.box_threshold >= 1) {
    throw InputError("box threshold must be a score below 1 (or negative for the model's own), got " +
                     format_general(options.box_threshold));
  }
  const BackendChoice choice = choose_backend(options.backend, options.device);
  const std::string& reason = choice.reason;
  if (choice.vulkan) {
    ContextOptions co;
    co.device = choice.device;
    ctx_ = std::make_unique<Context>(co);
    if (!options.keep_all) shared_ = std::make_shared<SharedActivations>(*ctx_);
    weights_ = std::make_shared<SharedWeights>(*ctx_);
    description_ = "vulkan (" + ctx_->info().name + ", " + ctx_->info().driver + "; " + reason + ")";
  } else {
    description_ = "cpu (Eigen; " + reason + ")";
  }
}

Engine::~Engine() = default;

Engine::Stage& Engine::stage(std::unique_ptr<Stage>& slot, Graph graph) {
  slot = std::make_unique<Stage>();
  slot->graph = std::move(graph);
  if (ctx_) {
    VulkanOptions vo;
    vo.keep_all = options_.keep_all;
    vo.timestamps = options_.timestamps;
    vo.shared = shared_;    // the stages run one after another
    vo.weights = weights_;  // a weight read by several graphs goes up once
    auto vb = std::make_unique<VulkanBackend>(*ctx_, slot->graph, vo);
    slot->vulkan = vb.get();
    slot->backend = std::move(vb);
  } else {
    CpuOptions co;
    co.keep_all = options_.keep_all;  // else each graph's intermediates share memory by lifetime
    auto cb = std::make_unique<CpuBackend>(slot->graph, co);
    slot->cpu = cb.get();
    slot->backend = std::move(cb);
  }
  return *slot;
}

void Engine::prepare(int h, int w) {
  if (encoder_ && levels_.input_h == h && levels_.input_w == w) return;
  levels_ = detector_levels(model_->config(), h, w);
  proposals_ = encoder_proposals(levels_);
  hands_.clear();
  encoder_.reset();
  decoder_.reset();
  stage(encoder_, build_encoder_graph(*model_, levels_));
  stage(decoder_, build_decoder_graph(*model_, levels_));
}

Engine::Stage& Engine::hand_stage(int K) {
  // One graph per hand count K. They share the hand-decoder weights (one
  // weight store) and the activation arena, but each holds its own recording
  // and input arena, so only a few counts are kept (the smallest goes first).
  constexpr size_t kKeptHandGraphs = 3;
  if (!hands_.count(K) && hands_.size() >= kKeptHandGraphs) hands_.erase(hands_.begin());
  std::unique_ptr<Stage>& slot = hands_[K];
  if (!slot) stage(slot, build_hand_decoder_graph(*model_, levels_, K));
  return *slot;
}

void Engine::build_graphs(int input_h, int input_w, int K) {
  if (input_h < 1 || input_w < 1 || K < 1)
    throw InputError("build_graphs: input " + std::to_string(input_h) + "x" + std::to_string(input_w) + " and K " +
                     std::to_string(K) + " must all be positive");
  if (input_h > kMaxLongEdge || input_w > kMaxLongEdge)
    throw InputError("build_graphs: input " + std::to_string(input_h) + "x" + std::to_string(input_w) +
                     " has a side longer than any model's long edge (at most " +
                     std::to_string(kMaxLongEdge) + ")");
  prepare(input_h, input_w);
  Stage& hands = hand_stage(K);
  // On Vulkan, plan the memory and record the sequences now too, which compiles the
  // pipelines: the first run() is then no slower than the next (bar a driver that
  // compiles at its first dispatch).
  for (Stage* s : {encoder_.get(), decoder_.get(), &hands})
    if (s->vulkan) s->vulkan->prepare();
}

std::vector<HandResult> Engine::run(const RgbImage& image, const Intrinsics<double>& K) {
  return run_image(image, K, nullptr);
}

std::vector<HandResult> Engine::run_with_boxes(const RgbImage& image, const Intrinsics<double>& K,
                                               const std::vector<std::array<double, 4>>& boxes) {
  for (size_t i = 0; i < boxes.size(); ++i) {
    const auto& b = boxes[i];
    for (double v : b)
      if (!std::isfinite(v)) throw InputError("run_with_boxes: a box holds a non-finite coordinate");
    // Such a box overlaps no query, and took query 0's hand without a word.
    const std::string box = "run_with_boxes: box " + std::to_string(i) + " [" + format_shortest(b[0]) + ", " +
                            format_shortest(b[1]) + ", " + format_shortest(b[2]) + ", " +
                            format_shortest(b[3]) + "]";
    if (!(b[2] > b[0] && b[3] > b[1]))
      throw InputError(box + " is empty or inverted (needs x1 > x0, y1 > y0)");
    if (box_outside_image(b, image.width, image.height))
      throw InputError(box + " lies wholly outside the " + std::to_string(image.width) + "x" +
                       std::to_string(image.height) + " image");
  }
  return run_image(image, K, &boxes);
}

std::vector<HandResult> Engine::run_with_selections(const RgbImage& image, const Intrinsics<double>& K,
                                                    const Selections& selections) {
  return run_image(image, K, nullptr, &selections);
}

std::vector<HandResult> Engine::run_image(const RgbImage& image, const Intrinsics<double>& K,
                                          const std::vector<std::array<double, 4>>* oracle_boxes,
                                          const Selections* selections) {
  // preprocess() checks the image, run_pipeline() the intrinsics, in that order.
  const auto t0 = Clock::now();
  const NetworkInput in = preprocess(image, model_->config().long_edge);
  const double pre = ms_since(t0);
  return run_pipeline(in, image.width, image.height, K, oracle_boxes, selections, pre);
}

std::vector<HandResult> Engine::run(const NetworkInput& in, int width, int height,
                                    const Intrinsics<double>& intrinsics) {
  // The input must be the one preprocess() makes of such an image: one of another size
  // (transposed, or of another long edge) would map the hands back to the wrong pixels.
  check_image_size(width, height, "image size");
  int w = 0, h = 0;
  resized_size(width, height, model_->config().long_edge, &w, &h);
  if (in.width != w || in.height != h)
    throw InputError("network input: a " + std::to_string(in.width) + "x" + std::to_string(in.height) +
                     " input for a " + std::to_string(width) + "x" + std::to_string(height) +
                     " image, which preprocess() resizes to " + std::to_string(w) + "x" + std::to_string(h) +
                     " at the model's long edge of " + std::to_string(model_->config().long_edge));
  return run_pipeline(in, width, height, intrinsics, nullptr);
}

std::vector<HandResult> Engine::run_pipeline(const NetworkInput& in, int width, int height,
                                             const Intrinsics<double>& intrinsics,
                                             const std::vector<std::array<double, 4>>* oracle_boxes,
                                             const Selections* selections, double preprocess_ms) {
  // Two threads in one Engine would share its graphs, buffers and results: refuse the second.
  if (running_.exchange(true)) throw Error(kBusy);
  struct Done {
    std::atomic<bool>& running;
    ~Done() { running = false; }
  } done{running_};
  check_intrinsics(intrinsics, width, height, "intrinsics");
  if (in.width < 1 || in.height < 1 || in.chw.size() != size_t(3) * size_t(in.width) * size_t(in.height))
    throw InputError("network input: " + std::to_string(in.chw.size()) + " values for a 3x" +
                     std::to_string(in.height) + "x" + std::to_string(in.width) + " image");
  for (size_t i = 0; i < in.chw.size(); ++i)
    if (!std::isfinite(in.chw[i]))
      throw InputError("network input holds a non-finite value at flat index " + std::to_string(i));
  const ModelConfig& c = model_->config();
  const int d = c.hidden_dim, T = c.text.num_tokens;
  times_ = {};
  times_.preprocess = preprocess_ms;  // set here, inside the one-call-at-a-time guard
  host_.clear();
  prepare(in.height, in.width);
  const std::string last_enc = std::to_string(c.enc_layers - 1), last_dec = std::to_string(c.dec_layers - 1);

  // Encoder graph: backbone, input projection, encoder layers, selection heads.
  auto t = Clock::now();
  HostTensor image({3, in.height, in.width});
  std::memcpy(image.f32(), in.chw.data(), in.chw.size() * sizeof(float));
  encoder_->backend->set_input("input", image);
  encoder_->backend->run();
  // Stage outputs are kept on the host: the next stage's graph may reuse the
  // device memory they were in (a shared activation arena).
  auto keep = [&](Stage& s, const std::string& name, bool inf_marks_invalid = false) -> const HostTensor& {
    HostTensor& t = host_[name] = s.backend->read(name);
    if (options_.check_finite) require_finite(t, name, inf_marks_invalid);
    return t;
  };
  const HostTensor& memory = keep(*encoder_, "enc_layer" + last_enc + "_memory");
  const HostTensor& text = keep(*encoder_, "enc_layer" + last_enc + "_text");
  const HostTensor& logits = keep(*encoder_, "enc_logits");
  times_.encoder_graph = ms_since(t);
  if (encoder_->cpu) {
    for (size_t i = 0; i < encoder_->graph.nodes().size(); ++i)
      if (is_backbone_node(encoder_->graph.nodes()[i].name)) times_.backbone += encoder_->cpu->node_ms()[i];
  } else if (options_.timestamps) {
    for (const auto& [label, ms] : encoder_->vulkan->timings())
      if (is_backbone_node(label)) times_.backbone += ms;
  }

  // Query selection (CPU): the tokens whose best text logit is highest.
  t = Clock::now();
  const int S = levels_.tokens(), Q = decoder_queries(c, levels_);
  std::vector<float> best(static_cast<size_t>(S));
  for (int s = 0; s < S; ++s) best[size_t(s)] = *std::max_element(logits.f32() + s * T, logits.f32() + (s + 1) * T);
  const std::vector<int> own_top = topk_indices(best.data(), S, Q);
  if (selections) {
    if (int(selections->topk.size()) != Q)
      throw InputError("selections: " + std::to_string(selections->topk.size()) + " top-k indices for " +
                       std::to_string(Q) + " decoder queries");
    for (int s : selections->topk)
      if (s < 0 || s >= S)
        throw InputError("selections: top-k index " + std::to_string(s) + " is outside the " +
                         std::to_string(S) + " image tokens");
    host_["own_topk_indices"] = index_tensor(own_top);
  }
  const std::vector<int>& top = selections ? selections->topk : own_top;
  // The selected tokens' memory rows (zero at an invalid proposal, as the
  // encoder masks them) and proposals: the decoder graph's box head reads them.
  HostTensor selected({Q, d}), selected_proposals({Q, 4});
  for (int q = 0; q < Q; ++q) {
    const int s = top[size_t(q)];
    const float valid = proposal_valid(proposals_, s) ? 1.f : 0.f;
    for (int j = 0; j < d; ++j) selected.f32()[int64_t(q) * d + j] = memory.f32()[int64_t(s) * d + j] * valid;
    std::memcpy(selected_proposals.f32() + q * 4, proposals_.f32() + int64_t(s) * 4, 16);
  }
  host_["topk_indices"] = index_tensor(top);
  times_.query_selection = ms_since(t);

  // Decoder graph.
  t = Clock::now();
  decoder_->backend->set_input("memory", memory);
  decoder_->backend->set_input("text", text);
  decoder_->backend->set_input("selected_memory", selected);
  decoder_->backend->set_input("selected_proposals", selected_proposals);
  decoder_->backend->run();
  keep(*decoder_, "enc_selected_coord_unsig", /*inf_marks_invalid=*/true);
  keep(*decoder_, "dec_reference");
  const HostTensor& hidden = keep(*decoder_, "dec_layer" + last_dec + "_hidden");
  const HostTensor& boxes = keep(*decoder_, "dec_layer" + last_dec + "_boxes");
  const HostTensor& references = keep(*decoder_, "dec_layer" + last_dec + "_references");
  const HostTensor& dec_logits = keep(*decoder_, "dec_layer" + last_dec + "_logits");
  times_.decoder = ms_since(t);

  // Score filter + NMS (CPU).
  t = Clock::now();
  std::vector<float> scores(static_cast<size_t>(Q));
  std::vector<BoxXYXY> xyxy(static_cast<size_t>(Q));
  for (int q = 0; q < Q; ++q) {
    float s = 0;
    for (int j = 0; j < T; ++j) s = std::max(s, sigmoid(dec_logits.f32()[q * T + j]));
    scores[size_t(q)] = s;
    const float* b = boxes.f32() + q * 4;
    xyxy[size_t(q)] = cxcywh_to_xyxy({b[0], b[1], b[2], b[3]});
  }
  std::vector<int> kept;
  if (!oracle_boxes) {
    kept = filter_detections(scores, xyxy, float(options_.box_threshold >= 0 ? options_.box_threshold : c.box_threshold),
                             float(c.nms_iou), c.max_hands);
    if (selections) {
      host_["own_kept_indices"] = index_tensor(kept);
      for (int q : selections->kept)
        if (q < 0 || q >= Q)
          throw InputError("selections: kept index " + std::to_string(q) + " is outside the " +
                           std::to_string(Q) + " decoder queries");
      kept = selections->kept;
    }
  } else {
    // As the reference: the pixel box in normalized coordinates ((x + 0.5) / W,
    // in float), the IoU with every query's final box, the first of equal maxima.
    const float w = float(width), h = float(height);
    for (const auto& b : *oracle_boxes) {
      const BoxXYXY g = {(float(b[0]) + 0.5f) / w, (float(b[1]) + 0.5f) / h, (float(b[2]) + 0.5f) / w,
                         (float(b[3]) + 0.5f) / h};
      int bi = 0;
      float best = -1;
      for (int q = 0; q < Q; ++q) {
        const float v = box_iou(xyxy[size_t(q)], g);
        if (v > best) best = v, bi = q;
      }
      kept.push_back(bi);
    }
  }
  host_["kept_indices"] = index_tensor(kept);
  times_.filter = ms_since(t);
  last_K_ = int(kept.size());
  if (kept.empty()) return {};

  // Hand decoder graph, batched over the K kept hands.
  t = Clock::now();
  const int K = int(kept.size()), J = c.hand.num_joints;
  HostTensor instances({K, d}), kept_references({K, 4});
  for (int k = 0; k < K; ++k) {
    std::memcpy(instances.f32() + k * d, hidden.f32() + int64_t(kept[size_t(k)]) * d, size_t(d) * 4);
    std::memcpy(kept_references.f32() + k * 4, references.f32() + kept[size_t(k)] * 4, 16);
  }
  const HandDecoderInputs hin = hand_decoder_inputs(*model_, instances, kept_references);
  Stage& hs = hand_stage(K);
  hs.backend->set_input("memory", memory);
  hs.backend->set_input("tokens", hin.tokens);
  hs.backend->set_input("ref_xy", hin.ref_xy);
  hs.backend->set_input("ref_wh", hin.ref_wh);
  if (hs.graph.has("instances") && hs.graph.tensor(hs.graph.find("instances")).kind == GraphTensor::Input)
    hs.backend->set_input("instances", hin.instances);
  hs.backend->run();
  const HostTensor& j2d = keep(hs, "hand_j2d");
  const HostTensor& j3d = keep(hs, "hand_j3d");
  HostTensor scale({K, 1});
  if (hs.graph.has("hand_scale")) scale = keep(hs, "hand_scale");
  else scale.fill(float(c.hand.scale_prior_m));  // variant `none`: the prior
  times_.hand_decoder = ms_since(t);

  // Metric solver (CPU, double), per hand.
  t = Clock::now();
  std::vector<SolverInput<double>> inputs(static_cast<size_t>(K));
  std::vector<HandResult> hands(static_cast<size_t>(K));
  for (int k = 0; k < K; ++k) {
    SolverInput<double>& si = inputs[size_t(k)];
    HandResult& h = hands[size_t(k)];
    const float* j3 = j3d.f32() + int64_t(k) * J * 3;
    for (int j = 0; j < J; ++j) {
      // Normalized coordinates span pixel edges: u = x·W − 0.5 in the original image.
      const float* j2 = j2d.f32() + (int64_t(k) * J + j) * 2;
      si.joints_2d(j, 0) = h.joints_2d[size_t(j)][0] = double(j2[0] * float(width) - 0.5f);
      si.joints_2d(j, 1) = h.joints_2d[size_t(j)][1] = double(j2[1] * float(height) - 0.5f);
      for (int a = 0; a < 3; ++a)  // root-subtracted so that joint 0 is exactly 0
        si.joints_rel(j, a) = h.joints_rel[size_t(j)][size_t(a)] = double(j3[j * 3 + a] - j3[a]);
    }
    si.scale = h.scale = double(scale.f32()[k]);
    h.score = scores[size_t(kept[size_t(k)])];
    const BoxXYXY& b = xyxy[size_t(kept[size_t(k)])];
    h.box = {double(b[0]) * width - 0.5, double(b[1]) * height - 0.5, double(b[2]) * width - 0.5,
             double(b[3]) * height - 0.5};
  }
  const std::vector<SolverOutput<double>> solved = solve_hands(intrinsics, inputs);
  for (int k = 0; k < K; ++k) set_solution(hands[size_t(k)], solved[size_t(k)]);
  times_.solver = ms_since(t);
  return hands;
}

bool Engine::has_tensor(const std::string& name) const {
  if (running_) throw Error(kBusy);
  if (host_.count(name) || (name == "enc_proposals" && encoder_)) return true;
  // Held by a graph and still readable: without keep_all an intermediate's memory may have
  // been reused, and tensor() would refuse it.
  auto readable = [&](const Stage* s) {
    return s->cpu ? s->cpu->readable(name) : s->vulkan && s->vulkan->readable(name);
  };
  for (const Stage* s : {encoder_.get(), decoder_.get()})
    if (s && s->graph.has(name)) return readable(s);
  auto it = hands_.find(last_K_);
  return it != hands_.end() && it->second->graph.has(name) && readable(it->second.get());
}

HostTensor Engine::tensor(const std::string& name) {
  if (running_) throw Error(kBusy);
  if (auto it = host_.find(name); it != host_.end()) return it->second;
  if (name == "enc_proposals" && encoder_) return proposals_;
  for (Stage* s : {encoder_.get(), decoder_.get()})
    if (s && s->graph.has(name)) return s->backend->read(name);
  auto it = hands_.find(last_K_);
  if (it != hands_.end() && it->second->graph.has(name)) return it->second->backend->read(name);
  throw InputError("no tensor '" + name + "' in the last run");
}

std::vector<std::string> Engine::stage_tensor_names() const {
  const ModelConfig& c = model_->config();
  std::vector<std::string> n = {"input"};
  for (size_t k = 0; k < c.backbone.out_indices.size(); ++k) n.push_back("backbone_out" + std::to_string(k));
  n.push_back("enc_src");
  for (int i = 0; i < c.enc_layers; ++i) {
    n.push_back("enc_layer" + std::to_string(i) + "_text");
    n.push_back("enc_layer" + std::to_string(i) + "_memory");
  }
  for (const char* s :
       {"enc_output_memory", "enc_logits", "topk_indices", "enc_selected_coord_unsig", "dec_reference"})
    n.push_back(s);
  for (int i = 0; i < c.dec_layers; ++i)
    for (const char* s : {"_hidden", "_references", "_boxes", "_logits"})
      n.push_back("dec_layer" + std::to_string(i) + s);
  n.push_back("kept_indices");
  if (last_K_ > 0) {
    for (int i = 0; i < c.hand.layers; ++i)
      for (const char* s : {"_tokens", "_ref_xy"}) n.push_back("hand_layer" + std::to_string(i) + s);
    n.push_back("hand_j2d");
    n.push_back("hand_j3d");
    if (c.hand.scale_token != ScaleToken::none) n.push_back("hand_scale");
  }
  return n;
}

std::vector<std::pair<std::string, const Engine::Stage*>> Engine::stages() const {
  std::vector<std::pair<std::string, const Stage*>> r;
  if (encoder_) r.push_back({"encoder", encoder_.get()});
  if (decoder_) r.push_back({"decoder", decoder_.get()});
  for (const auto& [k, s] : hands_) r.push_back({"hand_decoder K=" + std::to_string(k), s.get()});
  return r;
}

namespace {

// {stage name, f(its backend)} for every stage graph that runs on Vulkan.
template <class Stages, class F>
auto per_vulkan_stage(const Stages& stages, F f) {
  std::vector<std::pair<std::string, decltype(f(std::declval<const VulkanBackend&>()))>> r;
  for (const auto& [name, s] : stages)
    if (s->vulkan) r.push_back({name, f(*s->vulkan)});
  return r;
}

}  // namespace

uint64_t Engine::device_weight_bytes() const { return weights_ ? weights_->bytes() : 0; }

uint64_t Engine::device_activation_bytes() const {
  uint64_t n = shared_ ? shared_->size() : 0;
  for (const auto& [name, s] : stages())
    if (s->vulkan && !s->vulkan->shares_activations()) n += s->vulkan->peak_activation_bytes();
  return n;
}

std::vector<std::pair<std::string, std::pair<uint64_t, uint64_t>>> Engine::cpu_activation_bytes() const {
  std::vector<std::pair<std::string, std::pair<uint64_t, uint64_t>>> r;
  for (const auto& [name, s] : stages())
    if (s->cpu) r.push_back({name, {s->cpu->activation_bytes(), s->cpu->total_activation_bytes()}});
  return r;
}

uint64_t Engine::device_input_bytes() const {
  uint64_t n = 0;
  for (const auto& [name, s] : stages())
    if (s->vulkan) n += s->vulkan->input_bytes();
  return n;
}

std::vector<std::pair<std::string, uint64_t>> Engine::stage_activation_bytes() const {
  return per_vulkan_stage(stages(), [](const VulkanBackend& v) { return v.peak_activation_bytes(); });
}

std::vector<std::pair<std::string, uint64_t>> Engine::stage_weight_bytes() const {
  return per_vulkan_stage(stages(), [](const VulkanBackend& v) { return v.weight_bytes(); });
}

std::vector<std::pair<std::string, uint64_t>> Engine::stage_uploaded_weight_bytes() const {
  return per_vulkan_stage(stages(), [](const VulkanBackend& v) { return v.uploaded_weight_bytes(); });
}

std::vector<Engine::NodeTime> Engine::node_times() const {
  std::vector<NodeTime> r;
  for (const auto& [name, s] : stages()) {
    if (s->vulkan)
      for (const auto& [label, ms] : s->vulkan->timings()) r.push_back({name, label, ms});
    if (s->cpu)
      for (size_t i = 0; i < s->cpu->node_ms().size() && i < s->graph.nodes().size(); ++i)
        r.push_back({name, s->graph.nodes()[i].name, s->cpu->node_ms()[i]});
  }
  return r;
}

std::vector<std::pair<std::string, size_t>> Engine::stage_dispatches() const {
  return per_vulkan_stage(stages(), [](const VulkanBackend& v) { return v.dispatch_count(); });
}

uint64_t Engine::largest_stage_activation_bytes() const {
  uint64_t n = 0;
  for (const auto& [name, bytes] : stage_activation_bytes()) n = std::max(n, bytes);
  return n;
}

}  // namespace scalehp
