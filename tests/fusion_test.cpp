// The encoder's image–text fusion block in both forms (engine/detector.cpp):
// as SPEC §3 writes it and with the text folded into the image-side weights.
// In the committed tiny model the block's output is scaled by gamma ≈ 1e-4
// (fusion_init), too little for the golden tests to see a wrong fold, so its
// gammas are set near 1 here.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <functional>
#include <nlohmann/json.hpp>
#include <random>

#include "backend_cpu.h"
#include "backend_vulkan.h"
#include "detector.h"
#include "error.h"
#include "model.h"
#include "model_file.h"
#include "model_fixtures.h"
#include "op_harness.h"

namespace scalehp {
namespace {

const std::string kModel = std::string(SCALEHP_TEST_DATA) + "/golden/tiny/model.safetensors";

float max_abs(const HostTensor& t) {
  float m = 0;
  for (int64_t i = 0; i < t.numel(); ++i) m = std::max(m, std::abs(t.f32()[i]));
  return m;
}

// The tiny model with every fusion gamma set by `gamma` (of the element's index).
std::shared_ptr<Model> model_with_fusion_gammas(const std::function<float(size_t)>& gamma) {
  const int layers = Model::load(kModel)->config().enc_layers;
  std::vector<uint8_t> bytes = read_file_bytes(kModel, "model file");
  for (int i = 0; i < layers; ++i)
    for (const char* g : {"gamma_v", "gamma_l"})
      bytes = testing::model_with_tensor(
          std::move(bytes), "transformer.encoder.fusion_layers." + std::to_string(i) + "." + g, gamma);
  return Model::from_file(ModelFile::parse(bytes, "tiny, fusion gammas set"));
}

// The tiny model with every fusion gamma in [0.5, 1.1].
std::shared_ptr<Model> model_with_strong_fusion() {
  return model_with_fusion_gammas([](size_t k) { return 0.5f + 0.1f * float(k % 7); });
}

HostTensor random_image(int h, int w) {
  std::mt19937 rng(5);
  std::uniform_real_distribution<float> u(-2.f, 2.f);
  HostTensor t({3, h, w});
  for (int64_t i = 0; i < t.numel(); ++i) t.f32()[i] = u(rng);
  return t;
}

TEST(FusionBlock, FoldedMatchesUnfolded) {
  const std::shared_ptr<Model> m = model_with_strong_fusion();
  const ModelConfig& c = m->config();
  ASSERT_TRUE(fusion_folds_text(c));
  const DetectorLevels lv = detector_levels(c, 75, 118);  // not a multiple of any patch or window
  const Graph unfolded = build_encoder_graph(*m, lv, FusionForm::Unfolded);
  const Graph folded = build_encoder_graph(*m, lv, FusionForm::Folded);
  EXPECT_FALSE(unfolded.has("transformer.encoder.fusion_layers.0.attn.text_keys"));
  EXPECT_FALSE(folded.has("transformer.encoder.fusion_layers.0.attn.v_proj.out"));
  const HostTensor image = random_image(lv.input_h, lv.input_w);
  CpuBackend want(unfolded), cpu(folded);
  VulkanOptions keep;
  keep.keep_all = true;
  VulkanBackend vk(test::context(), folded, keep);
  for (Backend* b : std::initializer_list<Backend*>{&want, &cpu, &vk}) {
    b->set_input("input", image);
    b->run();
  }
  std::vector<std::string> names;
  for (int i = 0; i < c.enc_layers; ++i) {
    const std::string p = "transformer.encoder.fusion_layers." + std::to_string(i);
    for (const char* t : {".attn.text", ".attn.out_l_proj.out", ".image", ".text"}) names.push_back(p + t);
    names.push_back("enc_layer" + std::to_string(i) + "_memory");
  }
  names.push_back("enc_logits");
  for (const std::string& n : names) {
    const HostTensor w = want.read(n);
    // Products of up to d = 32 terms associated differently: float rounding
    // of the largest element, well under 1e-5.
    EXPECT_LE(test::max_rel_error(cpu.read(n), w), 1e-5) << n << " (CPU)";
    EXPECT_LE(test::max_rel_error(vk.read(n), w), 1e-5) << n << " (Vulkan)";
  }
  // The fusion's share of each stream is large enough for the bound to mean
  // something (in the committed model it is ~1e-4 of it).
  for (int i = 0; i < c.enc_layers; ++i) {
    const std::string p = "transformer.encoder.fusion_layers." + std::to_string(i);
    EXPECT_GT(max_abs(want.read(p + ".scaled_v")), 0.05f * max_abs(want.read(p + ".image"))) << p;
    EXPECT_GT(max_abs(want.read(p + ".scaled_l")), 0.05f * max_abs(want.read(p + ".text"))) << p;
  }
}

// Grounding DINO's fusion block is pre-norm with the residual on the normalised streams:
// LN(v) + gamma_v * dv and LN(l) + gamma_l * dl, which with the gammas 0 are the layer norms
// themselves. Both forms added the residual to the un-normalised v and l, which a converted
// public checkpoint would not expect.
TEST(FusionBlock, ItsResidualIsOnTheNormalisedStreams) {
  const std::shared_ptr<Model> m = model_with_fusion_gammas([](size_t) { return 0.f; });
  const ModelConfig& c = m->config();
  const DetectorLevels lv = detector_levels(c, 75, 118);
  const HostTensor image = random_image(lv.input_h, lv.input_w);
  for (const FusionForm form : {FusionForm::Unfolded, FusionForm::Folded}) {
    const Graph g = build_encoder_graph(*m, lv, form);  // the backend keeps a reference
    CpuBackend b(g);
    b.set_input("input", image);
    b.run();
    for (int i = 0; i < c.enc_layers; ++i) {
      const std::string p = "transformer.encoder.fusion_layers." + std::to_string(i);
      for (const auto& [out, norm] : {std::pair<std::string, std::string>{".image", ".layer_norm_v.out"},
                                      {".text", ".layer_norm_l.out"}}) {
        const HostTensor got = b.read(p + out), want = b.read(p + norm);
        ASSERT_EQ(got.shape, want.shape) << p + out;
        int64_t differ = 0;  // x + 0 is x: the same floats
        for (int64_t k = 0; k < got.numel(); ++k) differ += got.f32()[k] != want.f32()[k];
        EXPECT_EQ(differ, 0) << p + out << (form == FusionForm::Folded ? " (folded)" : "") << " of "
                             << got.numel();
      }
    }
  }
}

TEST(FusionBlock, FoldsWhereCheaper) {
  ModelConfig c;
  c.hidden_dim = 256;
  c.text.num_tokens = 4;
  c.text.fusion_heads = 4;
  c.text.fusion_embed_dim = 1024;  // gdino-swint: 16 folded columns against 1024
  EXPECT_TRUE(fusion_folds_text(c));
  c.hidden_dim = 64, c.text.fusion_embed_dim = 64;  // the bundled model
  EXPECT_TRUE(fusion_folds_text(c));
  c.text.num_tokens = 256;  // a long prompt: the folded scores would outnumber E
  EXPECT_FALSE(fusion_folds_text(c));
}

// A text mask row that allows no token: the reference's softmax is NaN there, and the engine
// spread the row's attention over the tokens it forbids (3 hands on the sample, not 2).
TEST(TextMask, ARowThatAllowsNoTokenIsRefusedNamingTheTensor) {
  std::vector<uint8_t> bytes = read_file_bytes(kModel, "model file");
  uint64_t n = 0;
  for (int i = 0; i < 8; ++i) n |= uint64_t(bytes[size_t(i)]) << (8 * i);
  const nlohmann::json header = nlohmann::json::parse(bytes.begin() + 8, bytes.begin() + 8 + long(n));
  const nlohmann::json& e = header.at("text.self_attention_mask");
  ASSERT_EQ(e.at("dtype"), "BOOL");
  const int64_t T = e.at("shape")[0].get<int64_t>();
  const size_t begin = 8 + n + e.at("data_offsets")[0].get<size_t>();
  std::fill(bytes.begin() + long(begin + size_t(T)), bytes.begin() + long(begin + 2 * size_t(T)), uint8_t(0));
  try {
    Model::from_file(ModelFile::parse(bytes, "tiny, row 1 masked"));
    ADD_FAILURE() << "a mask row that allows nothing was loaded";
  } catch (const InputError& err) {
    EXPECT_EQ(
        std::string(err.what()),
        "tiny, row 1 masked: tensor text.self_attention_mask: row 1 allows no token (text token 1 would "
        "attend to nothing)");
  }
}

}  // namespace
}  // namespace scalehp
