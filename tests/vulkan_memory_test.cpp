// Device memory of the Vulkan backend: weights uploaded once in the layout
// their consumers read, and one activation arena shared by graphs that run
// one after another.
#include <gtest/gtest.h>

#include <fstream>
#include <memory>
#include <random>

#include "backend_cpu.h"
#include "backend_vulkan.h"
#include "detector.h"
#include "hand_decoder.h"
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

// With keep_all, activations above maxMemoryAllocationSize (lowered here to
// 256 KiB; gdino-swint at 1280 px keeps 4.4 GB) go to several arenas, no tensor
// split across two: the same bits as one arena, every tensor readable after a
// poisoned run. A tensor larger than the limit is an error that names it.
TEST(ActivationSegments, KeepAllAboveTheAllocationLimitTakesSeveralArenas) {
  ContextOptions o;
  o.allocation_limit = 256 * 1024;
  Context small(o);
  std::mt19937 rng(41);
  const Graph g = chain(211, 96, 148, rng);  // five intermediates of 80-125 KiB
  VulkanOptions keep;
  keep.keep_all = true;
  VulkanBackend split(small, g, keep), whole(context(), g, keep);
  const HostTensor xv = random_tensor({211, 96}, rng);
  for (VulkanBackend* b : {&split, &whole}) {
    b->set_input("x", xv);
    b->poison(0x7fc00000u);
    b->run();
  }
  EXPECT_GE(split.activation_arenas(), 3u);
  EXPECT_EQ(whole.activation_arenas(), 1u);
  CpuBackend cpu(g);
  cpu.set_input("x", xv);
  cpu.run();
  for (const char* t : {"h", "n", "e", "o", "out"}) {
    const HostTensor got = split.read(t);
    EXPECT_EQ(got.bytes, whole.read(t).bytes) << t;
    EXPECT_LE(max_rel_error(got, cpu.read(t)), 1e-5) << t;
  }
  EXPECT_TRUE(small.validation_messages().empty());

  Graph big;
  const TensorId w = big.weight("w", random_tensor({256, 64}, rng));
  big.keep(big.add1("linear", {big.input("x", {300, 64}), w}, {}, "y"));  // 300 KiB
  VulkanBackend too_big(small, big, keep);
  try {
    too_big.set_input("x", random_tensor({300, 64}, rng));  // plans the graph
    too_big.run();
    ADD_FAILURE() << "a 300-KiB tensor planned under a 256-KiB allocation limit";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("tensor y [300,256]"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("maxMemoryAllocationSize"), std::string::npos) << e.what();
  }
}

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

namespace {

// x [M,64] -> linear(w1, b1, gelu) -> "h"; x2 [M,70] -> linear(w2, b2) -> "y".
// linear packs w1 (K = 64) and reads w2 (K = 70) as is.
Graph two_linears(int64_t M, const std::map<std::string, HostTensor>& w) {
  Graph g;
  TensorId x = g.input("x", {M, 64}), x2 = g.input("x2", {M, 70});
  g.keep(g.add1("linear", {x, g.weight("w1", w.at("w1")), g.weight("b1", w.at("b1"))}, {{"act", "gelu"}}, "h"));
  g.keep(g.add1("linear", {x2, g.weight("w2", w.at("w2")), g.weight("b2", w.at("b2"))}, {}, "y"));
  return g;
}

void expect_matches_cpu(VulkanBackend& vk, const Graph& g, int64_t M, std::mt19937& rng) {
  const HostTensor xv = random_tensor({M, 64}, rng), x2v = random_tensor({M, 70}, rng);
  vk.set_input("x", xv);
  vk.set_input("x2", x2v);
  vk.run();
  for (const char* out : {"h", "y"})  // fp32, another summation order
    EXPECT_LE(max_rel_error(vk.read(out), run_cpu(g, {{"x", xv}, {"x2", x2v}}, out)), 1e-5) << out << ", M " << M;
}

}  // namespace

// Two graphs of other shapes over the same weights, with one weight store:
// the second uploads only the weight the first lacks; a weight of the same
// name but other bytes is not mistaken for the stored one; a graph's weights
// leave the device with the last graph that reads them.
TEST(SharedWeights, GraphsOverTheSameWeightsUploadThemOnce) {
  std::mt19937 rng(35);
  std::map<std::string, HostTensor> w{{"w1", random_tensor({72, 64}, rng)}, {"b1", random_tensor({72}, rng)},
                                      {"w2", random_tensor({29, 70}, rng)}, {"b2", random_tensor({29}, rng)}};
  const HostTensor w3 = random_tensor({44, 64}, rng);
  Graph ga = two_linears(37, w), gb = two_linears(5, w);
  TensorId x = gb.find("x");
  gb.keep(gb.add1("linear", {x, gb.weight("w3", w3)}, {}, "z"));  // only in B
  auto store = std::make_shared<SharedWeights>(context());
  VulkanOptions so;
  so.weights = store;
  auto a = std::make_unique<VulkanBackend>(context(), ga, so);
  const uint64_t a_bytes = footprint(packed(w.at("w1")).nbytes()) + footprint(w.at("b1").nbytes()) +
                           footprint(w.at("w2").nbytes()) + footprint(w.at("b2").nbytes());
  EXPECT_EQ(a->weight_bytes(), a_bytes);
  EXPECT_EQ(a->uploaded_weight_bytes(), a_bytes);
  EXPECT_EQ(store->bytes(), a_bytes);
  EXPECT_EQ(store->uploads(), 4u);
  {
    VulkanBackend b(context(), gb, so);
    EXPECT_EQ(b.weight_bytes(), a_bytes + footprint(packed(w3).nbytes()));
    EXPECT_EQ(b.uploaded_weight_bytes(), footprint(packed(w3).nbytes())) << "only w3 goes up";
    EXPECT_EQ(store->bytes(), a_bytes + footprint(packed(w3).nbytes()));
    EXPECT_EQ(store->uploads(), 5u);
    EXPECT_EQ(b.packed_range(0, 1).arena, a->packed_range(0, 1).arena) << "one packed w1 for both graphs";
    EXPECT_EQ(b.packed_range(0, 1).offset, a->packed_range(0, 1).offset);
    EXPECT_EQ(b.range(gb.find("w2")).arena, a->range(ga.find("w2")).arena);
    EXPECT_EQ(b.range(gb.find("w2")).offset, a->range(ga.find("w2")).offset);
    EXPECT_FALSE(b.range(gb.find("w1")).valid()) << "every consumer packs w1: no original";
    for (int rep = 0; rep < 2; ++rep) {
      expect_matches_cpu(*a, ga, 37, rng);
      expect_matches_cpu(b, gb, 5, rng);
    }
    EXPECT_EQ(b.read("w1").bytes, w.at("w1").bytes) << "a weight read by name comes from the host copy";
  }
  EXPECT_EQ(store->bytes(), a_bytes) << "w3 left with the only graph that read it";

  // Same names, other values of w2: C gets its own w2 and shares the rest.
  std::map<std::string, HostTensor> w_other = w;
  w_other["w2"] = random_tensor({29, 70}, rng);
  Graph gc = two_linears(11, w_other);
  VulkanBackend c(context(), gc, so);
  EXPECT_EQ(c.uploaded_weight_bytes(), footprint(w_other.at("w2").nbytes()));
  const BufferRange c_w2 = c.range(gc.find("w2")), a_w2 = a->range(ga.find("w2"));
  EXPECT_FALSE(c_w2.arena == a_w2.arena && c_w2.offset == a_w2.offset) << "another w2 is another weight";
  expect_matches_cpu(c, gc, 11, rng);

  // A reads w1 packed; D reads it as is too (add): D adds the original only.
  Graph gd = two_linears(72, w);  // M = 72: x [72,64] adds to w1 [72,64]
  gd.keep(gd.add1("add", {gd.find("x"), gd.find("w1")}, {}, "s"));
  VulkanBackend d(context(), gd, so);
  EXPECT_EQ(d.uploaded_weight_bytes(), footprint(w.at("w1").nbytes()));
  EXPECT_TRUE(d.range(gd.find("w1")).valid());
  expect_matches_cpu(d, gd, 72, rng);

  a.reset();  // C and D still hold what A uploaded
  EXPECT_EQ(store->bytes(), a_bytes + footprint(w_other.at("w2").nbytes()) + footprint(w.at("w1").nbytes()));
  expect_matches_cpu(c, gc, 11, rng);
  expect_matches_cpu(d, gd, 72, rng);
}

// The engine's hand-decoder graphs for K = 1 and K = 3 read the same weights
// and the same per-hand attention mask: the second uploads only its two row
// permutations (stream-major <-> hand-major over its K hands' tokens, so other
// tensors for each K), and the engine's weight total counts each weight once.
TEST(SharedWeights, EngineHandDecodersShareWeights) {
  const std::string dir = std::string(SCALEHP_SOURCE_DIR) + "/tests/data/golden/tiny/";
  std::shared_ptr<Model> model = Model::load(dir + "model.safetensors");
  const RgbImage image = load_image(dir + "image.png");
  const NetworkInput in = preprocess(image, model->config().long_edge);
  const Intrinsics<double> K{130, 130, 58.5, 37};
  EngineOptions o;
  o.backend = "vulkan";
  Engine engine(model, o);
  engine.build_graphs(in.height, in.width, 1);
  // Built is planned and recorded: the memory is there before the first run (it was 0,
  // and the first run paid the allocation and the pipelines).
  EXPECT_GT(engine.device_activation_bytes(), 0u);
  EXPECT_GT(engine.device_input_bytes(), 0u);
  const uint64_t with_k1 = engine.device_weight_bytes();
  engine.build_graphs(in.height, in.width, 3);
  auto per_k_bytes = [&](int k) {
    const Graph g = build_hand_decoder_graph(*model, detector_levels(model->config(), in.height, in.width), k);
    return footprint(g.tensor(g.find("hand_major_rows")).value.nbytes()) +
           footprint(g.tensor(g.find("stream_major_rows")).value.nbytes());
  };
  EXPECT_EQ(engine.device_weight_bytes(), with_k1 + per_k_bytes(3)) << "K = 3 finds every other weight on the device";
  std::map<std::string, uint64_t> reads, uploaded;
  for (const auto& [stage, bytes] : engine.stage_weight_bytes()) reads[stage] = bytes;
  for (const auto& [stage, bytes] : engine.stage_uploaded_weight_bytes()) uploaded[stage] = bytes;
  ASSERT_EQ(reads.size(), 4u);  // encoder, decoder, hand decoder K=1 and K=3
  EXPECT_GT(reads.at("hand_decoder K=3"), 0u);
  EXPECT_EQ(reads.at("hand_decoder K=3") - per_k_bytes(3), reads.at("hand_decoder K=1") - per_k_bytes(1));
  EXPECT_EQ(uploaded.at("hand_decoder K=3"), per_k_bytes(3));
  uint64_t sum_uploaded = 0, sum_reads = 0;
  for (const auto& [stage, bytes] : uploaded) sum_uploaded += bytes;
  for (const auto& [stage, bytes] : reads) sum_reads += bytes;
  EXPECT_EQ(engine.device_weight_bytes(), sum_uploaded);
  EXPECT_LT(engine.device_weight_bytes(), sum_reads);
  // The K = 3 graph the golden image needs is the prebuilt one, and its
  // results match the CPU backend's.
  EngineOptions co;
  co.backend = "cpu";
  Engine cpu(model, co);
  const std::vector<HandResult> got = engine.run(image, K), want = cpu.run(image, K);
  ASSERT_EQ(got.size(), 3u) << "the golden model keeps three hands";
  ASSERT_EQ(want.size(), 3u);
  EXPECT_EQ(engine.stage_weight_bytes().size(), 4u) << "no graph was built again";
  EXPECT_LE(max_rel_error(engine.tensor("hand_j3d"), cpu.tensor("hand_j3d")), 1e-4);
  EXPECT_LE(max_rel_error(engine.tensor("hand_j2d"), cpu.tensor("hand_j2d")), 1e-4);
}

// stray_writes, which the op tests call after every run, finds a word written outside every
// tensor's allocation: here one put in the padding a 256-byte alignment leaves after a
// tensor of 28 bytes. A last vec4 store into the tensor's own 16 bytes is not one.
TEST(ActivationArena, AWriteOutsideEveryTensorIsFound) {
  ContextOptions o;
  o.min_alignment = 256;
  Context ctx(o);
  Graph g;
  const TensorId x = g.input("x", {7});
  g.keep(g.add1("relu", {x}, {}, "out"));
  VulkanOptions no_views;
  no_views.views = false;
  VulkanBackend vk(ctx, g, no_views);
  std::mt19937 rng(5);
  vk.set_input("x", random_tensor({7}, rng));
  const uint32_t poison = 0xdeadbeefu;
  vk.poison(poison);
  vk.run();
  EXPECT_EQ(vk.stray_writes(poison), "");
  const BufferRange out = vk.range(g.find("out"));
  ASSERT_EQ(out.size, 28u);
  const float one = 1.f;
  upload(BufferRange{out.arena, out.offset + 28, 4}, &one, 4);  // the tensor's own padding
  EXPECT_EQ(vk.stray_writes(poison), "");
  upload(BufferRange{out.arena, out.offset + 64, 4}, &one, 4);
  EXPECT_EQ(vk.stray_writes(poison),
            "byte " + std::to_string(out.offset + 64) +
                " of activation arena 0 holds 0x3f800000, 32 bytes past the end of tensor 'out' [7]");
}
