// Device memory of the Vulkan backend: weights uploaded once in the layout
// their consumers read, and one activation arena shared by graphs that run
// one after another.
#include <gtest/gtest.h>

#include <fstream>
#include <memory>

#include "backend_cpu.h"
#include "backend_vulkan.h"
#include "op_harness.h"
#include "scalehp.h"

using namespace scalehp;
using scalehp::test::context;
using scalehp::test::max_rel_error;
using scalehp::test::random_tensor;

namespace {

uint64_t footprint(uint64_t bytes) { return align_up(std::max<uint64_t>(bytes, 16), context().alignment()); }

HostTensor packed(const HostTensor& w) {
  HostTensor p = get_op("linear").pack(context(), 1, w, Attrs{});
  EXPECT_FALSE(p.bytes.empty()) << "linear packs w when K % 4 == 0";
  return p;
}

HostTensor run_cpu(const Graph& g, const std::map<std::string, HostTensor>& inputs, const std::string& out) {
  CpuBackend cpu(g);
  for (const auto& [name, v] : inputs) cpu.set_input(name, v);
  cpu.run();
  return cpu.read(out);
}

}  // namespace

// w1 feeds two linear nodes (both pack it: one shared packed copy, no
// original); w2 has K = 70, not a multiple of 4, which linear reads
// unpacked (original only).
TEST(WeightMemory, OnlyThePackedCopyWhenEveryConsumerPacks) {
  std::mt19937 rng(31);
  Graph g;
  const HostTensor w1 = random_tensor({72, 64}, rng), b1 = random_tensor({72}, rng);
  const HostTensor w2 = random_tensor({29, 70}, rng), b2 = random_tensor({29}, rng);
  TensorId x = g.input("x", {37, 64}), x2 = g.input("x2", {37, 70});
  TensorId tw1 = g.weight("w1", w1), tb1 = g.weight("b1", b1);
  TensorId tw2 = g.weight("w2", w2), tb2 = g.weight("b2", b2);
  TensorId h = g.add1("linear", {x, tw1, tb1}, {{"act", "gelu"}}, "h");
  TensorId h2 = g.add1("linear", {x, tw1}, {}, "h2");
  g.keep(g.add1("add", {h, h2}, {}, "s"));
  g.keep(g.add1("linear", {x2, tw2, tb2}, {}, "y"));
  VulkanBackend vk(context(), g);

  const HostTensor p1 = packed(w1);
  // N = 72 is a multiple of 4: the packed copy is exactly as large as w1.
  EXPECT_EQ(p1.nbytes(), w1.nbytes());
  EXPECT_EQ(vk.weight_bytes(), footprint(p1.nbytes()) + footprint(b1.nbytes()) + footprint(w2.nbytes()) +
                                   footprint(b2.nbytes()));
  EXPECT_FALSE(vk.range(tw1).valid()) << "w1 has no unpacked copy on the device";
  EXPECT_TRUE(vk.range(tw2).valid());
  EXPECT_EQ(vk.packed_range(0, 1).offset, vk.packed_range(1, 1).offset) << "one packed copy for both nodes";
  EXPECT_FALSE(vk.packed_range(3, 1).valid());

  const HostTensor xv = random_tensor({37, 64}, rng), x2v = random_tensor({37, 70}, rng);
  vk.set_input("x", xv);
  vk.set_input("x2", x2v);
  vk.run();
  for (const char* out : {"s", "y"})  // fp32, another summation order
    EXPECT_LE(max_rel_error(vk.read(out), run_cpu(g, {{"x", xv}, {"x2", x2v}}, out)), 1e-5) << out;
  // Reading a weight back by name still works: it comes from the host copy.
  EXPECT_EQ(vk.read("w1").bytes, w1.bytes);
}

// w is read packed by linear and as is by add: both copies go up.
TEST(WeightMemory, KeepsTheOriginalWhenSomeNodeReadsItUnpacked) {
  std::mt19937 rng(32);
  Graph g;
  const HostTensor w = random_tensor({21, 64}, rng);  // N = 21: packed columns padded to 24
  TensorId x = g.input("x", {21, 64});
  TensorId tw = g.weight("w", w);
  g.keep(g.add1("linear", {x, tw}, {}, "y"));
  g.keep(g.add1("add", {x, tw}, {}, "z"));
  VulkanBackend vk(context(), g);
  const HostTensor p = packed(w);
  EXPECT_EQ(p.shape, (Shape{64, 24}));
  EXPECT_EQ(vk.weight_bytes(), footprint(p.nbytes()) + footprint(w.nbytes()));
  EXPECT_TRUE(vk.range(tw).valid());
  EXPECT_TRUE(vk.packed_range(0, 1).valid());
  EXPECT_FALSE(vk.packed_range(1, 1).valid());
  const HostTensor xv = random_tensor({21, 64}, rng);
  vk.set_input("x", xv);
  vk.run();
  EXPECT_LE(max_rel_error(vk.read("y"), run_cpu(g, {{"x", xv}}, "y")), 1e-5);
  EXPECT_LE(max_rel_error(vk.read("z"), run_cpu(g, {{"x", xv}}, "z")), 1e-6);  // one add per element
  EXPECT_EQ(vk.read("w").bytes, w.bytes);
}

namespace {

// A small MLP-like chain: linear (packed), gelu, layernorm, linear, softmax.
Graph chain(int64_t M, int64_t K, int64_t N, std::mt19937& rng) {
  Graph g;
  TensorId x = g.input("x", {M, K});
  TensorId w1 = g.weight("w1", random_tensor({N, K}, rng)), b1 = g.weight("b1", random_tensor({N}, rng));
  TensorId w2 = g.weight("w2", random_tensor({K, N}, rng));
  TensorId gam = g.weight("gamma", random_tensor({N}, rng)), bet = g.weight("beta", random_tensor({N}, rng));
  TensorId h = g.add1("linear", {x, w1, b1}, {{"act", "gelu"}}, "h");
  TensorId n = g.add1("layernorm", {h, gam, bet}, {}, "n");
  TensorId e = g.add1("exp", {n}, {}, "e");
  TensorId o = g.add1("linear", {e, w2, kNoTensor, x}, {}, "o");
  g.keep(g.add1("softmax", {o}, {}, "out"));
  return g;
}

}  // namespace

// Two graphs on one arena, run A, B, A, B, A, B on fresh random inputs: the
// same results as each graph on its own arena. B is larger, so planning B
// reallocates the arena and A re-records once; after that both re-submit
// their recordings although the other graph overwrote the arena in between.
TEST(SharedActivations, AlternatingGraphsMatchSeparateArenas) {
  std::mt19937 rng(33);
  Graph ga = chain(37, 64, 72, rng), gb = chain(211, 96, 148, rng);
  auto shared = std::make_shared<SharedActivations>(context());
  VulkanOptions so;
  so.shared = shared;
  VulkanBackend a(context(), ga, so), b(context(), gb, so);
  VulkanBackend a_alone(context(), ga), b_alone(context(), gb);
  for (int round = 0; round < 3; ++round) {
    for (auto [g, s, alone, M, K] : {std::make_tuple(&ga, &a, &a_alone, 37, 64), std::make_tuple(&gb, &b, &b_alone, 211, 96)}) {
      const HostTensor xv = random_tensor({M, K}, rng);
      s->set_input("x", xv);
      alone->set_input("x", xv);
      s->run();
      alone->run();
      const HostTensor got = s->read("out"), want = alone->read("out");
      EXPECT_EQ(got.bytes, want.bytes) << "round " << round << ", " << (s == &a ? "A" : "B");
      EXPECT_LE(max_rel_error(got, run_cpu(*g, {{"x", xv}}, "out")), 1e-5);
    }
    // B ran last and its activations cover A's: A's output is gone, an error.
    EXPECT_THROW(a.read("out"), Error);
    EXPECT_NO_THROW(b.read("out"));
    EXPECT_NO_THROW(a.read("x")) << "inputs and weights are not in the shared arena";
  }
  EXPECT_GT(b.peak_activation_bytes(), a.peak_activation_bytes());
  EXPECT_EQ(shared->size(), b.peak_activation_bytes());
  EXPECT_EQ(a.recordings(), 2u) << "A re-records once, after B grew the arena";
  EXPECT_EQ(b.recordings(), 1u);
  // A runs again: readable again, and B's output is now the overwritten one.
  a.run();
  EXPECT_NO_THROW(a.read("out"));
  EXPECT_THROW(b.read("out"), Error);
}

// The arena grows when a later graph needs more, and every graph re-binds;
// the graph that did not ask for the growth must still compute correctly.
TEST(SharedActivations, GrowthAfterBothWereRecorded) {
  std::mt19937 rng(34);
  Graph ga = chain(45, 32, 40, rng), gb = chain(17, 32, 24, rng);
  auto shared = std::make_shared<SharedActivations>(context());
  VulkanOptions so;
  so.shared = shared;
  VulkanBackend a(context(), ga, so), b(context(), gb, so);
  const HostTensor xa = random_tensor({45, 32}, rng), xb = random_tensor({300, 32}, rng);
  a.set_input("x", xa);
  a.run();
  b.set_input("x", random_tensor({17, 32}, rng));
  b.run();
  // B's input grows: B re-plans, the arena is reallocated under A's recording.
  gb.reshape_input("x", {300, 32});
  b.set_input("x", xb);
  b.run();
  EXPECT_EQ(shared->size(), b.peak_activation_bytes());
  a.poison();
  a.run();
  EXPECT_LE(max_rel_error(a.read("out"), run_cpu(ga, {{"x", xa}}, "out")), 1e-5);
  EXPECT_EQ(a.recordings(), 2u);
  EXPECT_TRUE(context().validation_messages().empty());
}

// The engine's stages share one arena as large as the largest stage, with the
// same hands as an engine whose stages each keep their own (keep_all), and
// the stage outputs stay readable by name.
TEST(SharedActivations, EngineStagesShareOneArena) {
  const std::string dir = std::string(SCALEHP_SOURCE_DIR) + "/tests/data/golden/tiny/";
  std::shared_ptr<Model> model = Model::load(dir + "model.safetensors");
  const RgbImage image = load_image(dir + "image.png");
  const Intrinsics<double> K{130, 130, 58.5, 37};
  EngineOptions shared_o, separate_o;
  shared_o.backend = separate_o.backend = "vulkan";
  separate_o.keep_all = true;
  Engine shared(model, shared_o), separate(model, separate_o);
  for (int rep = 0; rep < 2; ++rep) {
    const std::vector<HandResult> a = shared.run(image, K), b = separate.run(image, K);
    ASSERT_EQ(a.size(), b.size());
    ASSERT_GT(a.size(), 0u) << "the golden model keeps three hands";
    for (size_t k = 0; k < a.size(); ++k)
      for (int j = 0; j < 21; ++j)
        for (int x = 0; x < 3; ++x) EXPECT_EQ(a[k].joints_cam[size_t(j)][size_t(x)], b[k].joints_cam[size_t(j)][size_t(x)]);
  }
  EXPECT_EQ(shared.device_activation_bytes(), shared.largest_stage_activation_bytes());
  auto sum = [](const Engine& e) {
    uint64_t n = 0;
    for (const auto& [stage, bytes] : e.stage_activation_bytes()) n += bytes;
    return n;
  };
  EXPECT_EQ(shared.stage_activation_bytes().size(), 3u);  // encoder, decoder, hand decoder
  EXPECT_LT(shared.device_activation_bytes(), sum(shared));
  EXPECT_EQ(separate.device_activation_bytes(), sum(separate)) << "keep_all: one arena per graph";
  for (const char* name : {"enc_logits", "enc_layer0_memory", "dec_layer1_boxes", "hand_j3d"})
    EXPECT_LE(max_rel_error(shared.tensor(name), separate.tensor(name)), 0) << name;
}
