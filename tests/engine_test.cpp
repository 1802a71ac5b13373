// The Vulkan runtime, the graph, the scheduler and the two backends.
#include <gtest/gtest.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "backend_cpu.h"
#include "backend_vulkan.h"
#include "op_harness.h"
#include "vk_kernel.h"
#include "vk_sequence.h"

using namespace scalehp;
using scalehp::test::context;

namespace {

VulkanOptions options(bool keep_all, bool timestamps) {
  VulkanOptions o;
  o.keep_all = keep_all;
  o.timestamps = timestamps;
  return o;
}

// A deliberately wrong relu: it runs the real relu on all but the last four
// elements (relu writes whole vec4s), which the harness must catch through
// the NaN poison.
OpDef wrong_relu() {
  OpDef d;  // borrows relu's reference (looked up late: registration order is unspecified)
  d.name = "test_relu_skipping_last";
  d.inputs = {{"x", "any"}};
  d.infer = [](const std::vector<Shape>& in, const Attrs&) { return std::vector<Shape>{in[0]}; };
  d.cpu = [](CpuArgs& a) { get_op("relu").cpu(a); };
  d.vulkan = [](VulkanArgs& a) {
    const int64_t n = a.in[0].numel() - 4;
    DeviceTensor x{{n}, DType::F32, a.in[0].range}, y{{n}, DType::F32, a.out[0].range};
    x.range.size = y.range.size = uint64_t(n) * 4;
    VulkanArgs shorter{a.ctx, a.seq, {x}, {y}, a.scratch, a.attrs, a.label};
    get_op("relu").vulkan(shorter);
  };
  return d;
}
SCALEHP_REGISTER_OP(test_relu_skipping_last, wrong_relu());

HostTensor filled(Shape s, float v) {
  HostTensor t(std::move(s));
  t.fill(v);
  return t;
}

// Sets an environment variable for its lifetime and puts back what was there
// (its value, or its absence) however the test leaves.
class ScopedEnv {
 public:
  ScopedEnv(const char* name, const std::string& value) : name_(name) {
    if (const char* old = std::getenv(name)) old_ = old;
    setenv(name, value.c_str(), 1);
  }
  ~ScopedEnv() {
    if (old_)
      setenv(name_, old_->c_str(), 1);
    else
      unsetenv(name_);
  }
  ScopedEnv(const ScopedEnv&) = delete;
  ScopedEnv& operator=(const ScopedEnv&) = delete;

 private:
  const char* name_;
  std::optional<std::string> old_;
};

// Collects the validation messages of its lifetime instead of failing the
// test on them, and puts the failing hook back however the test leaves.
struct CapturedValidation {
  std::vector<std::string> seen;
  CapturedValidation() {
    set_validation_hook([this](const std::string& m) { seen.push_back(m); });
  }
  ~CapturedValidation() {
    set_validation_hook([](const std::string& m) { ADD_FAILURE() << "Vulkan validation " << m; });
    context().clear_validation_messages();
  }
};

}  // namespace

TEST(Context, ValidationIsOnInTestsAndRecordsMessages) {
  Context& ctx = context();
  ASSERT_TRUE(ctx.validation()) << "ctest sets SCALEHP_VALIDATION=1";
  // A misaligned texel view is a validation error; catch it with a local hook.
  CapturedValidation captured;
  Arena arena(ctx, 4096, "t");
  VkBufferViewCreateInfo vci{};
  vci.sType = VK_STRUCTURE_TYPE_BUFFER_VIEW_CREATE_INFO;
  vci.buffer = arena.buffer();
  vci.format = VK_FORMAT_R32_SFLOAT;
  vci.offset = 3;  // not a multiple of minTexelBufferOffsetAlignment
  vci.range = 64;
  VkBufferView view = VK_NULL_HANDLE;
  vkCreateBufferView(ctx.device(), &vci, nullptr, &view);
  if (view) vkDestroyBufferView(ctx.device(), view, nullptr);
  EXPECT_FALSE(captured.seen.empty());
  EXPECT_FALSE(ctx.validation_messages().empty());
}

// The layer runs synchronization validation too, so every test that records
// dispatches also checks the barriers between them. Prove it is on: a copy
// that reads what a fill just wrote, with no barrier between them, is a
// read-after-write hazard.
TEST(Context, SynchronizationValidationReportsAMissingBarrier) {
  Context& ctx = context();
  CapturedValidation captured;
  Arena arena(ctx, 4096, "t");
  VkCommandPoolCreateInfo pci{};
  pci.sType = VK_STRUCTURE_TYPE_COMMAND_POOL_CREATE_INFO;
  pci.queueFamilyIndex = ctx.queue_family();
  VkCommandPool pool = VK_NULL_HANDLE;
  ASSERT_EQ(vkCreateCommandPool(ctx.device(), &pci, nullptr, &pool), VK_SUCCESS);
  VkCommandBufferAllocateInfo ai{};
  ai.sType = VK_STRUCTURE_TYPE_COMMAND_BUFFER_ALLOCATE_INFO;
  ai.commandPool = pool;
  ai.level = VK_COMMAND_BUFFER_LEVEL_PRIMARY;
  ai.commandBufferCount = 1;
  VkCommandBuffer cb = VK_NULL_HANDLE;
  ASSERT_EQ(vkAllocateCommandBuffers(ctx.device(), &ai, &cb), VK_SUCCESS);
  VkCommandBufferBeginInfo bi{};
  bi.sType = VK_STRUCTURE_TYPE_COMMAND_BUFFER_BEGIN_INFO;
  ASSERT_EQ(vkBeginCommandBuffer(cb, &bi), VK_SUCCESS);
  vkCmdFillBuffer(cb, arena.buffer(), 0, 256, 0x3f800000u);
  VkBufferCopy region{0, 1024, 256};
  vkCmdCopyBuffer(cb, arena.buffer(), arena.buffer(), 1, &region);
  vkEndCommandBuffer(cb);
  vkDestroyCommandPool(ctx.device(), pool, nullptr);
  bool hazard = false;
  for (const std::string& m : captured.seen)
    hazard = hazard || m.find("SYNC-HAZARD-READ-AFTER-WRITE") != std::string::npos;
  EXPECT_TRUE(hazard) << captured.seen.size() << " messages, none a read-after-write hazard";
}

// The knobs that run a suite as a discrete GPU with a 256-byte offset
// alignment would (ctest's vulkan.staging_align256), and their checks.
TEST(Context, StagingAndAlignmentKnobsFromTheEnvironment) {
  ContextOptions o;
  o.min_alignment = 256;
  EXPECT_EQ(Context(o).alignment(), 256u);
  o.min_alignment = 48;
  EXPECT_THROW(Context{o}, Error);
  {
    ScopedEnv alignment("SCALEHP_MIN_ALIGNMENT", "512"), staging("SCALEHP_FORCE_STAGING", "1");
    Context ctx(ContextOptions{});
    EXPECT_EQ(ctx.alignment(), 512u);
    EXPECT_TRUE(ctx.force_staging());
  }
  for (const char* bad : {"100", "8", "1M", "131072"}) {
    ScopedEnv alignment("SCALEHP_MIN_ALIGNMENT", bad);
    try {
      Context ctx(ContextOptions{});
      ADD_FAILURE() << bad << " was taken";
    } catch (const InputError& e) {
      EXPECT_NE(std::string(e.what()).find("SCALEHP_MIN_ALIGNMENT"), std::string::npos) << e.what();
    }
  }
  // The switches are 0 or 1: "yes" or "true" was taken as off, so that asking
  // for validation that way ran without it, silently.
  for (const char* name : {"SCALEHP_VALIDATION", "SCALEHP_FORCE_STAGING"}) {
    for (const char* bad : {"yes", "true", "on", "2", " 1"}) {
      ScopedEnv env(name, bad);
      try {
        Context ctx(ContextOptions{});
        ADD_FAILURE() << name << "=" << bad << " was taken";
      } catch (const InputError& e) {
        EXPECT_EQ(std::string(e.what()), std::string(name) + "='" + bad + "' must be 1 (on) or 0 (off)");
      }
    }
    ScopedEnv off(name, "0");
    EXPECT_NO_THROW(Context{ContextOptions{}});
  }
  {
    ScopedEnv staging("SCALEHP_FORCE_STAGING", "0");
    EXPECT_FALSE(Context(ContextOptions{}).force_staging());
  }
}

TEST(Context, DeviceChoiceByIndexAndName) {
  auto devices = list_devices();
  ASSERT_FALSE(devices.empty());
  EXPECT_GT(devices[0].subgroup_size, 0u);
  EXPECT_GT(devices[0].max_storage_buffer_range, 0u);
  EXPECT_THROW(Context(ContextOptions{"no-such-gpu-name", 0}), InputError);
  EXPECT_THROW(Context(ContextOptions{"99", 0}), InputError);
  Context by_name(ContextOptions{devices[0].name.substr(0, 4), 0});
  EXPECT_EQ(by_name.info().name, devices[0].name);
}

// A device without what the shaders need is never picked by default, and an
// explicit choice of it is refused with the reason (not a pipeline that
// fails to build or a subgroupAdd that computes nonsense).
TEST(Context, DevicesTheShadersCannotRunOnAreSaidAndSkipped) {
  const uint32_t full = VK_SUBGROUP_FEATURE_BASIC_BIT | VK_SUBGROUP_FEATURE_VOTE_BIT |
                        VK_SUBGROUP_FEATURE_ARITHMETIC_BIT | VK_SUBGROUP_FEATURE_BALLOT_BIT;
  EXPECT_EQ(device_unusable(VK_API_VERSION_1_3, full), "");
  EXPECT_NE(device_unusable(VK_API_VERSION_1_3, VK_SUBGROUP_FEATURE_BASIC_BIT).find("subgroup arithmetic"),
            std::string::npos);
  EXPECT_NE(device_unusable(VK_API_VERSION_1_0, full).find("Vulkan 1.0.0 only"), std::string::npos);
  for (const DeviceInfo& d : list_devices()) EXPECT_EQ(d.unusable, "") << d.name;  // lavapipe can

  auto device = [](uint32_t index, const char* type, const char* name, bool usable) {
    DeviceInfo d;
    d.index = index;
    d.type = type;
    d.name = name;
    if (!usable) d.unusable = "it has no subgroup arithmetic";
    return d;
  };
  const std::vector<DeviceInfo> three = {device(0, "cpu", "llvmpipe", true),
                                         device(1, "discrete", "Old GPU", false),
                                         device(2, "integrated", "iGPU", true)};
  EXPECT_EQ(choose_device(three, ""), 2u);     // the usable integrated GPU before the unusable discrete one
  EXPECT_EQ(choose_device(three, "old"), 1u);  // asked for by name: the Context then says why not
  EXPECT_EQ(choose_device({three[0], three[1]}, ""), 0u);
  EXPECT_EQ(choose_device({device(0, "cpu", "llvmpipe", true), device(1, "discrete", "GPU", true)}, ""), 1u);
  // An index past an unsigned long threw std::out_of_range ("error: stoul", exit 1).
  for (const std::string big : {"99999999999999999999999", "4294967296", "0000000000003", "3"}) {
    try {
      choose_device(three, big);
      ADD_FAILURE() << big;
    } catch (const InputError& e) {
      EXPECT_EQ(std::string(e.what()),
                "device " + big + " does not exist (3 devices; see `scalehp devices`)");
    }
  }
  EXPECT_EQ(choose_device(three, "000000002"), 2u);
  EXPECT_EQ(choose_device(three, "00000000000000000001"), 1u);
  EXPECT_EQ(choose_device(three, "0"), 0u);
}

TEST(Arena, AlignsRangesAndRefusesOverflow) {
  Context& ctx = context();
  Arena a(ctx, 1000, "small");
  BufferRange r1 = a.allocate(5, "t1"), r2 = a.allocate(40, "t2");
  EXPECT_EQ(r2.offset % ctx.alignment(), 0u);
  EXPECT_GE(r2.offset, r1.offset + 5);
  EXPECT_THROW(a.allocate(4096, "too_big"), Error);
  EXPECT_THROW(Arena(ctx, ctx.info().max_memory_allocation + 1, "huge"), Error);
}

// Memory properties of a device: heaps {size, device-local?}, types {flags, heap}.
VkPhysicalDeviceMemoryProperties memory_of(std::vector<std::pair<uint64_t, bool>> heaps,
                                           std::vector<std::pair<VkMemoryPropertyFlags, uint32_t>> types) {
  VkPhysicalDeviceMemoryProperties m{};
  m.memoryHeapCount = uint32_t(heaps.size());
  for (size_t h = 0; h < heaps.size(); ++h)
    m.memoryHeaps[h] = {heaps[h].first,
                        heaps[h].second ? VkMemoryHeapFlags(VK_MEMORY_HEAP_DEVICE_LOCAL_BIT) : 0u};
  m.memoryTypeCount = uint32_t(types.size());
  for (size_t t = 0; t < types.size(); ++t) m.memoryTypes[t] = {types[t].first, types[t].second};
  return m;
}

// Which memory an arena takes on the kinds of device there are: zero-copy only
// on the device's main heap, never a discrete GPU's BAR window first, and
// staging in system memory there.
TEST(Arena, MemoryTypesByKindOfDevice) {
  const VkMemoryPropertyFlags L = VK_MEMORY_PROPERTY_DEVICE_LOCAL_BIT,
                              H = VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT,
                              C = VK_MEMORY_PROPERTY_HOST_COHERENT_BIT,
                              K = VK_MEMORY_PROPERTY_HOST_CACHED_BIT;
  const uint64_t GiB = 1ull << 30;
  using V = std::vector<uint32_t>;
  // lavapipe: one heap, one type that is everything.
  const auto cpu = memory_of({{2 * GiB, true}}, {{L | H | C | K, 0}});
  EXPECT_EQ(arena_memory_types(cpu, 1, false), V({0}));
  EXPECT_EQ(arena_memory_types(cpu, 1, true), V({0}));
  // Integrated GPU: a device-local type, then one also host-visible.
  const auto igpu = memory_of({{8 * GiB, true}}, {{L, 0}, {L | H | C, 0}});
  EXPECT_EQ(arena_memory_types(igpu, 3, false), V({1, 0}));
  EXPECT_EQ(arena_memory_types(igpu, 3, true), V({1, 0}));
  // Discrete GPU without resizable BAR: VRAM, system memory, a 256 MiB BAR heap.
  const auto dgpu = memory_of({{8 * GiB, true}, {16 * GiB, false}, {256ull << 20, true}},
                              {{L, 0}, {H | C, 1}, {H | C | K, 1}, {L | H | C, 2}});
  EXPECT_EQ(arena_memory_types(dgpu, 15, false), V({0, 3, 1, 2}));
  EXPECT_EQ(arena_memory_types(dgpu, 15, true), V({1, 2, 3, 0}));
  EXPECT_EQ(arena_memory_types(dgpu, 0b1001, false), V({0, 3}));  // the buffer allows two types
  // The same with resizable BAR: all of VRAM is host-visible, so zero-copy.
  const auto rebar = memory_of({{8 * GiB, true}, {16 * GiB, false}}, {{L, 0}, {H | C, 1}, {L | H | C, 0}});
  EXPECT_EQ(arena_memory_types(rebar, 7, false), V({2, 0, 1}));
  EXPECT_EQ(arena_memory_types(rebar, 7, true), V({2, 1, 0}));
  EXPECT_TRUE(arena_memory_types(rebar, 0, false).empty());
}

TEST(Harness, CatchesAnOutputElementLeftUnwritten) {
  auto r = scalehp::test::parity("test_relu_skipping_last", {{{43}}}, 1e-6, 77);
  EXPECT_FALSE(r);
  EXPECT_NE(std::string(r.message()).find("[43]"), std::string::npos) << r.message();
  EXPECT_NE(std::string(r.message()).find("seed 77"), std::string::npos) << r.message();  // to repeat it
}

// A chain a -> relu -> exp -> sigmoid -> ... : each intermediate dies after
// its consumer, so the arena needs two slots, not n.
TEST(Scheduler, ReusesActivationMemoryByLifetime) {
  Graph g;
  TensorId x = g.input("x", {300, 256});
  TensorId t = x;
  const char* ops[] = {"relu", "exp", "sigmoid", "gelu"};
  for (int i = 0; i < 12; ++i) t = g.add1(ops[i % 4], {t}, {}, "h" + std::to_string(i));
  g.keep(t);
  VulkanBackend vk(context(), g);
  vk.prepare();
  const uint64_t one = 300 * 256 * 4;
  EXPECT_EQ(vk.total_activation_bytes(), 12 * one);
  EXPECT_EQ(vk.peak_activation_bytes(), 2 * one);
  // Neighbours in the chain never share bytes; h0 and h2 do.
  EXPECT_FALSE(vk.range(g.find("h0")).overlaps(vk.range(g.find("h1"))));
  EXPECT_TRUE(vk.range(g.find("h0")).overlaps(vk.range(g.find("h2"))));
  // A chain of dependent nodes needs a barrier before every node but the first.
  EXPECT_EQ(vk.sequence().barrier_count(), 11u);
}

// Independent nodes share one barrier-free stretch; the join needs one.
TEST(Scheduler, BarriersOnlyOnRealDependencies) {
  Graph g;
  TensorId x = g.input("x", {43, 7}), y = g.input("y", {43, 7});
  TensorId a = g.add1("relu", {x}, {}, "a");
  TensorId b = g.add1("exp", {y}, {}, "b");
  TensorId c = g.add1("sigmoid", {x}, {}, "c");
  TensorId s = g.add1("add", {a, b}, {}, "s");
  TensorId m = g.add1("mul", {s, c}, {}, "m");
  g.keep(m);
  VulkanBackend vk(context(), g, options(true, false));
  vk.prepare();
  EXPECT_EQ(vk.sequence().dispatch_count(), 5u);
  // a, b, c read only inputs: no barrier; s reads a and b: barrier; m reads s.
  EXPECT_EQ(vk.sequence().barrier_before(), (std::vector<size_t>{3, 4}));
}

TEST(Backends, IntermediatesReadBackByNameOnBoth) {
  Graph g;
  TensorId x = g.input("x", {7, 43});
  TensorId e = g.add1("exp", {x}, {}, "e");
  TensorId r = g.add1("relu", {e}, {}, "r");
  TensorId s = g.add1("add", {r, x}, {}, "s");
  g.keep(s);
  std::mt19937 rng(7);
  HostTensor xv = scalehp::test::random_tensor({7, 43}, rng);
  CpuBackend cpu(g);
  VulkanBackend keep_all(context(), g, options(true, false));
  VulkanBackend reuse(context(), g);
  for (Backend* b : {(Backend*)&cpu, (Backend*)&keep_all, (Backend*)&reuse}) {
    b->set_input("x", xv);
    b->run();
  }
  for (const char* name : {"x", "e", "r", "s"}) {
    HostTensor want = cpu.read(name), got = keep_all.read(name);
    EXPECT_LE(scalehp::test::max_rel_error(got, want), 1e-5) << name;
  }
  // e's bytes are reused by s in the lifetime plan: reading it is an error, not garbage.
  EXPECT_LE(scalehp::test::max_rel_error(reuse.read("s"), cpu.read("s")), 1e-5);
  EXPECT_THROW(reuse.read("nonexistent"), Error);
  EXPECT_THROW(cpu.read("nonexistent"), Error);
}

// Runs `g` on the CPU backend and, poisoned first, on Vulkan with and without
// views, and checks the named outputs of both against the CPU's. Returns the
// backend with views (for placement checks); `copies_dispatches` gets the
// dispatch count without them.
static std::unique_ptr<VulkanBackend> run_with_and_without_views(
    const Graph& g, const std::map<std::string, HostTensor>& inputs, const std::vector<std::string>& outputs,
    size_t* copies_dispatches) {
  CpuBackend cpu(g);
  for (const auto& [name, value] : inputs) cpu.set_input(name, value);
  cpu.run();
  VulkanOptions copies;
  copies.views = false;
  auto with = std::make_unique<VulkanBackend>(context(), g);
  VulkanBackend without(context(), g, copies);
  for (VulkanBackend* vk : {with.get(), &without}) {
    vk->poison();
    for (const auto& [name, value] : inputs) vk->set_input(name, value);
    vk->run();
    for (const std::string& name : outputs)
      EXPECT_LE(scalehp::test::max_rel_error(vk->read(name), cpu.read(name)), 1e-5)
          << name << (vk == with.get() ? " (views)" : " (copies)");
  }
  *copies_dispatches = without.dispatch_count();
  return with;
}

// Views (VulkanOptions::views): a reshape and a slice of whole rows name
// their input's bytes instead of copying them, also a view of a view and a
// view of a graph input; a column slice, or rows at an offset the bindings do
// not allow, still copy. A root must stay alive for its views' readers: the
// big tensors made before the last one reads c would otherwise take c's bytes.
TEST(Backends, ViewsNameTheirInputsBytesAndMatchTheCopies) {
  std::mt19937 rng(23);
  Graph g;
  TensorId x = g.input("x", {9, 12});
  TensorId w = g.weight("w", scalehp::test::random_tensor({8, 12}, rng));
  TensorId a = g.add1("linear", {x, w}, {}, "a");  // [9,8]
  // c is read only through views, the last one late: none of them is kept.
  TensorId c = g.add1("linear", {x, g.weight("w2", scalehp::test::random_tensor({8, 12}, rng))}, {}, "c");
  TensorId rows = g.add1("slice", {c}, {{"start", "4"}, {"length", "5"}}, "rows");  // c's bytes from 128
  TensorId flat = g.add1("reshape", {rows}, {{"shape", "40"}}, "flat");             // a view of a view
  TensorId odd = g.add1("slice", {a}, {{"start", "1"}, {"length", "3"}}, "odd");    // from 32 bytes
  TensorId cols = g.add1("slice", {a}, {{"axis", "1"}, {"start", "2"}, {"length", "3"}}, "cols");  // a copy
  TensorId xrows = g.add1("slice", {x}, {{"start", "4"}, {"length", "2"}}, "xrows");  // in the input arena
  TensorId big = x;
  for (int i = 0; i < 4; ++i)
    big = g.add1(i % 2 ? "mul" : "exp", i % 2 ? std::vector<TensorId>{big, big} : std::vector<TensorId>{big});
  TensorId back = g.add1("reshape", {flat}, {{"shape", "5,8"}}, "back");
  TensorId big5 = g.add1("slice", {big}, {{"start", "0"}, {"length", "5"}}, "big5");  // a view at 0
  TensorId big58 = g.add1("slice", {big5}, {{"axis", "1"}, {"start", "0"}, {"length", "8"}});
  TensorId late = g.add1("add", {back, big58}, {}, "late");
  for (TensorId t : {odd, cols, xrows, late}) g.keep(t);
  size_t copies = 0;
  const auto vk = run_with_and_without_views(g, {{"x", scalehp::test::random_tensor({9, 12}, rng)}},
                                             {"odd", "cols", "xrows", "late"}, &copies);
  const VulkanBackend& with = *vk;
  const uint64_t al = context().alignment();
  auto bound_at = [&](TensorId t, TensorId root, uint64_t bytes) {
    return with.range(t).arena == with.range(root).arena &&
           with.range(t).offset == with.range(root).offset + bytes;
  };
  EXPECT_TRUE(bound_at(rows, c, 128) || 128 % al) << "alignment " << al;
  EXPECT_TRUE(bound_at(flat, c, 128) || 128 % al);
  EXPECT_TRUE(bound_at(xrows, x, 4 * 12 * 4) || 192 % al);
  EXPECT_EQ(bound_at(odd, a, 32), 32 % al == 0);
  EXPECT_FALSE(bound_at(cols, a, 8));
  // Each view is a dispatch fewer: big5, xrows and odd where their offsets
  // allow; rows where 128 bytes do, and flat and back always (where rows is a
  // copy, they are views of it at offset 0).
  const size_t views = 1 + (192 % al == 0) + (32 % al == 0) + (128 % al == 0) + 2;
  EXPECT_EQ(copies - with.dispatch_count(), views);
  EXPECT_TRUE(context().validation_messages().empty());
}

// Joins (OpDef::joins, with VulkanOptions::views): a concat whose parts are
// all intermediates has each part's producer write into its output, also
// inside a concat of concats and for one-row column joins; a concat with a
// graph input among its parts, a part given twice, a part another concat
// already holds and a multi-row column join copy. A part read after the
// concat, and slices that become parts (each copies into the concat instead
// of being a view), come out right too.
TEST(Backends, ConcatPartsAreWrittenInPlaceAndMatchTheCopies) {
  std::mt19937 rng(29);
  Graph g;
  TensorId x = g.input("x", {8, 12});
  auto lin = [&](const char* name, int rows_out) {
    return g.add1("linear",
                  {x, g.weight(std::string(name) + ".w", scalehp::test::random_tensor({rows_out, 12}, rng))},
                  {}, name);
  };
  // big is the largest tensor and dead once q is made: unless pqr's bytes are
  // live from p's producer on, big may share them, and writing p there
  // would corrupt it before q reads it.
  TensorId big = lin("big", 48);
  TensorId p = lin("p", 4);
  TensorId q = g.add1("linear", {big, g.weight("q.w", scalehp::test::random_tensor({4, 48}, rng))}, {}, "q");
  TensorId r = lin("r", 4), s = lin("s", 4);            // [8,4] each
  TensorId pq = g.add1("concat", {p, q}, {}, "pq");     // in place
  TensorId pqr = g.add1("concat", {pq, r}, {}, "pqr");  // in place, pq inside it
  TensorId x4 = g.input("x4", {8, 4});
  TensorId sx = g.add1("concat", {s, x4}, {}, "sx");       // copies: x4 is an input
  TensorId ss = g.add1("concat", {s, s}, {}, "ss");        // copies: s twice
  TensorId again = g.add1("concat", {r, s}, {}, "again");  // copies: r is pqr's
  TensorId row1 = g.add1("slice", {p}, {{"start", "0"}, {"length", "1"}});
  TensorId row2 = g.add1("slice", {q}, {{"start", "2"}, {"length", "1"}});
  TensorId wide = g.add1("concat", {row1, row2}, {{"axis", "1"}}, "wide");  // [1,8], in place
  TensorId tall = g.add1("concat", {s, r}, {{"axis", "1"}}, "tall");        // [8,8], copies
  TensorId late = g.add1("mul", {p, q}, {}, "late");                        // p, q read after pq
  for (TensorId t : {pqr, sx, ss, again, wide, tall, late}) g.keep(t);
  size_t copies = 0;
  const auto vk = run_with_and_without_views(
      g,
      {{"x", scalehp::test::random_tensor({8, 12}, rng)}, {"x4", scalehp::test::random_tensor({8, 4}, rng)}},
      {"pqr", "sx", "ss", "again", "wide", "tall", "late"}, &copies);
  const VulkanBackend& with = *vk;
  auto inside = [&](TensorId part, TensorId whole, uint64_t at) {
    return with.range(part).arena == with.range(whole).arena &&
           with.range(part).offset == with.range(whole).offset + at;
  };
  const uint64_t al = context().alignment();
  const bool rows_aligned = (8 * 4 * 4) % al == 0;  // a part of 8 rows of 4 floats
  EXPECT_EQ(inside(p, pqr, 0) && inside(q, pqr, 128) && inside(pq, pqr, 0) && inside(r, pqr, 256),
            rows_aligned);
  EXPECT_FALSE(inside(s, sx, 0));
  EXPECT_FALSE(inside(s, ss, 0));
  EXPECT_FALSE(inside(r, again, 128));
  EXPECT_FALSE(inside(s, tall, 0));
  // The one-row parts are copies of p's and q's rows (q's row 2 at 32 bytes).
  EXPECT_EQ(inside(row1, wide, 0) && inside(row2, wide, 16), 16 % al == 0);
  EXPECT_LT(with.dispatch_count(), copies);
  EXPECT_TRUE(context().validation_messages().empty());
}

TEST(Backends, WrongInputShapeIsAnInputErrorAndReshapeReplans) {
  Graph g;
  TensorId x = g.input("x", {5, 8});
  g.keep(g.add1("sigmoid", {x}, {}, "y"));
  VulkanBackend vk(context(), g);
  EXPECT_THROW(vk.set_input("x", filled({5, 9}, 1.f)), InputError);
  vk.set_input("x", filled({5, 8}, 0.f));
  vk.run();
  EXPECT_NEAR(vk.read("y").f32()[39], 0.5f, 1e-7);
  g.reshape_input("x", {3, 2});
  vk.set_input("x", filled({3, 2}, 100.f));
  vk.run();
  HostTensor y = vk.read("y");
  EXPECT_EQ(y.shape, (Shape{3, 2}));
  EXPECT_NEAR(y.f32()[5], 1.f, 1e-7);
  EXPECT_EQ(vk.recordings(), 2u);
}

// >= 100 dispatches in one command buffer, one submit; run again without
// re-recording, and compare with the CPU backend.
TEST(Scheduler, HundredsOfDispatchesInOneSubmitAndRerun) {
  Graph g;
  TensorId x = g.input("x", {43, 256});
  TensorId bias = g.input("bias", {256});
  TensorId t = x;
  for (int i = 0; i < 120; ++i)
    t = g.add1(i % 2 ? "sigmoid" : "add", i % 2 ? std::vector<TensorId>{t} : std::vector<TensorId>{t, bias},
               {}, "n" + std::to_string(i));
  g.keep(t);
  std::mt19937 rng(3);
  HostTensor xv = scalehp::test::random_tensor({43, 256}, rng), bv = scalehp::test::random_tensor({256}, rng);
  CpuBackend cpu(g);
  cpu.set_input("x", xv);
  cpu.set_input("bias", bv);
  cpu.run();
  VulkanBackend vk(context(), g, options(false, true));
  vk.set_input("x", xv);
  vk.set_input("bias", bv);
  vk.run();
  EXPECT_EQ(vk.sequence().dispatch_count(), 120u);
  EXPECT_LE(scalehp::test::max_rel_error(vk.read("n119"), cpu.read("n119")), 1e-5);
  EXPECT_EQ(vk.timings().size(), 120u);
  vk.poison();
  HostTensor x2 = scalehp::test::random_tensor({43, 256}, rng);
  vk.set_input("x", x2);
  cpu.set_input("x", x2);
  vk.run();
  cpu.run();
  EXPECT_EQ(vk.recordings(), 1u);
  EXPECT_LE(scalehp::test::max_rel_error(vk.read("n119"), cpu.read("n119")), 1e-5);
}

// Tensors larger than maxStorageBufferRange are split along rows by the ops;
// a lowered limit exercises that on small shapes, against the CPU backend.
TEST(Scheduler, OpsSplitBindingsAboveMaxStorageBufferRange) {
  ContextOptions o;
  o.storage_range_limit = 64 * 1024;  // 64 KiB: a [300,256] float tensor needs 5 bindings
  Context ctx(o);
  Graph g;
  std::mt19937 rng(11);
  TensorId x = g.input("x", {300, 256});
  TensorId w = g.weight("w", scalehp::test::random_tensor({256, 256}, rng));
  TensorId gamma = g.weight("gamma", scalehp::test::random_tensor({256}, rng));
  TensorId h = g.add1("linear", {x, w, kNoTensor, x}, {{"act", "gelu"}}, "h");
  TensorId n = g.add1("layernorm", {h, gamma, gamma}, {}, "n");
  TensorId s = g.add1("softmax", {n}, {}, "s");
  TensorId e = g.add1("add", {s, h}, {}, "e");
  g.keep(e);
  HostTensor xv = scalehp::test::random_tensor({300, 256}, rng);
  CpuBackend cpu(g);
  VulkanBackend vk(ctx, g, options(true, false));
  for (Backend* b : {(Backend*)&cpu, (Backend*)&vk}) {
    b->set_input("x", xv);
    b->run();
  }
  EXPECT_GT(vk.sequence().dispatch_count(), 4u * 4u);
  for (const char* t : {"h", "n", "s", "e"})
    EXPECT_LE(scalehp::test::max_rel_error(vk.read(t), cpu.read(t)), 1e-4) << t;
  EXPECT_TRUE(ctx.validation_messages().empty());
}

// Every form of the splitting ops, one op a graph, under the lowered limit: linear with w a
// runtime input (linear.comp) and a graph weight (packed), with bias and residual; softmax
// with a per-row and a broadcast mask; layernorm with its residual; unary and binary
// elementwise ops (a row-broadcast operand too). Fresh inputs, poisoned outputs, row
// counts that leave a short last chunk.
TEST(Scheduler, EveryFormOfTheSplittingOpsSplitsItsBindings) {
  ContextOptions o;
  o.storage_range_limit = 64 * 1024;
  Context ctx(o);
  std::mt19937 rng(scalehp::testing::test_seed());
  using scalehp::test::Case;
  const std::vector<std::pair<const char*, Case>> forms = {
      {"linear", {{{301, 256}, {200, 256}, {200}, {301, 200}}, {{"act", "gelu"}}}},
      {"linear", {{{301, 256}, {200, 256}, {200}, {301, 200}}, {{"act", "relu"}}, {"w", "b"}}},
      {"linear", {{{301, 43}, {70, 43}, {}, {}}}},
      {"softmax", {{{301, 100}, {301, 100}}}},
      {"softmax", {{{301, 100}, {100}}}},
      {"layernorm", {{{301, 100}, {100}, {100}, {301, 100}}, {}, {"gamma", "beta"}}},
      {"relu", {{{301, 100}}}},
      {"gelu", {{{301, 100}}}},
      {"add", {{{301, 100}, {301, 100}}}},
      {"mul", {{{301, 100}, {100}}}},
  };
  for (const auto& [op, c] : forms) {
    const OpDef& def = get_op(op);
    const std::vector<HostTensor> in = scalehp::test::random_inputs(def, c, rng);
    const Graph g = scalehp::test::op_graph(def, c, in);
    CpuBackend cpu(g);
    VulkanBackend vk(ctx, g, options(true, false));
    for (Backend* b : {(Backend*)&cpu, (Backend*)&vk}) scalehp::test::set_op_inputs(*b, g, def, in);
    cpu.run();
    vk.poison(0xdeadbeefu);
    vk.run();
    const std::string what = scalehp::test::describe(op, c);
    EXPECT_GT(vk.sequence().dispatch_count(), 1u) << what << ": not split";
    EXPECT_LE(scalehp::test::max_rel_error(vk.read("out"), cpu.read("out")), 1e-4) << what;
  }
  EXPECT_TRUE(ctx.validation_messages().empty());
}

// An op that does not split its bindings, on a tensor over the limit: the input is too large
// for the device, an InputError that says so (one image failed, the run goes on), and not
// an Error that asked the user to "split the tensor".
TEST(Scheduler, ABindingOverADeviceLimitIsAnInputTooLargeForTheDevice) {
  ContextOptions o;
  o.storage_range_limit = 64 * 1024;
  Context ctx(o);
  Graph g;
  std::mt19937 rng(12);
  const TensorId a = g.input("a", {300, 128}), b = g.input("b", {300, 128});
  g.keep(g.add1("concat", {a, b}, {{"axis", "1"}}, "ab"));  // [300, 256]: 300 KiB
  VulkanBackend vk(ctx, g, options(true, false));
  vk.set_input("a", scalehp::test::random_tensor({300, 128}, rng));
  vk.set_input("b", scalehp::test::random_tensor({300, 128}, rng));
  try {
    vk.run();
    ADD_FAILURE() << "a 300 KiB binding ran under a 64 KiB limit";
  } catch (const InputError& e) {
    const std::string said = e.what();
    EXPECT_NE(said.find("node ab (concat): "), std::string::npos) << said;
    EXPECT_NE(
        said.find(
            "is 300 KiB, more than the device's maxStorageBufferRange (64 KiB); too large for this Vulkan "
            "device (the CPU backend has no such limit)"),
        std::string::npos)
        << said;
  }
  EXPECT_TRUE(ctx.validation_messages().empty());
}

TEST(Context, PipelineCacheIsWrittenPerUser) {
  std::string dir = "/tmp/scalehp_cache_test_" + std::to_string(::getpid());
  std::string path;
  {
    ScopedEnv cache("XDG_CACHE_HOME", dir);
    Context ctx(ContextOptions{"", 0});
    path = ctx.pipeline_cache_path();
    Graph g;
    g.keep(g.add1("relu", {g.input("x", {7})}, {}, "y"));
    VulkanBackend vk(ctx, g);
    vk.warm();
  }
  EXPECT_EQ(path.rfind(dir + "/scalehp/pipelines-", 0), 0u) << path;
  {
    // A relative XDG_CACHE_HOME is ignored, as the XDG specification asks: it made
    // ./relative/scalehp in the run's working directory.
    ScopedEnv cache("XDG_CACHE_HOME", "relative");
    ScopedEnv home("HOME", dir + "/home");
    ScopedEnv mesa("MESA_SHADER_CACHE_DISABLE", "true");  // Mesa's own cache would take the relative one
    EXPECT_EQ(Context(ContextOptions{"", 0})
                  .pipeline_cache_path()
                  .rfind(dir + "/home/.cache/scalehp/pipelines-", 0),
              0u);
  }
  EXPECT_FALSE(std::filesystem::exists("relative"));
  FILE* f = std::fopen(path.c_str(), "rb");
  ASSERT_NE(f, nullptr) << path;
  std::fseek(f, 0, SEEK_END);
  EXPECT_GT(std::ftell(f), 16);  // at least the Vulkan cache header
  std::fclose(f);
  std::system(("rm -rf " + dir).c_str());
}

// Discrete GPUs have no zero-copy memory: weights, readbacks and poisoning go
// through staging copies; force_staging takes that path on lavapipe too. A
// staged readback reuses the context's staging arena: after the first reads
// have grown it to the largest tensor, further runs and reads allocate no
// device memory, and never hand back a previous copy's bytes.
TEST(Backends, StagingPathMatchesZeroCopyAndReusesOneArena) {
  ContextOptions o;
  o.force_staging = true;
  Context ctx(o);
  Graph g;
  std::mt19937 rng(17);
  TensorId x = g.input("x", {43, 20});
  TensorId w = g.weight("w", scalehp::test::random_tensor({7, 20}, rng));
  g.keep(g.add1("linear", {x, w}, {{"act", "relu"}}, "small"));  // 43x7
  g.keep(g.add1("mul", {x, x}, {}, "large"));                    // 43x20
  VulkanBackend vk(ctx, g);
  CpuBackend cpu(g);
  uint64_t after_first = 0;
  for (int run = 0; run < 3; ++run) {
    HostTensor xv = scalehp::test::random_tensor({43, 20}, rng);
    vk.poison();
    vk.set_input("x", xv);
    vk.run();
    cpu.set_input("x", xv);
    cpu.run();
    for (const char* name : {"small", "large", "small"})
      EXPECT_LE(scalehp::test::max_rel_error(vk.read(name), cpu.read(name)), 1e-5) << name << " run " << run;
    if (run == 0) after_first = ctx.staging_allocations();
  }
  EXPECT_GE(after_first, 1u);
  EXPECT_LE(after_first, 2u);  // the small tensor's arena, then one that holds the large one
  EXPECT_EQ(ctx.staging_allocations(), after_first);
  EXPECT_TRUE(ctx.validation_messages().empty());
}

// Memory reuse creates write-after-read hazards without any data dependency:
// c may take a's bytes once a is dead, but b still reads a in the same
// barrier-free stretch, so the scheduler must put a barrier before c.
TEST(Scheduler, BarrierBeforeReusingBytesAnEarlierNodeReads) {
  Graph g;
  TensorId x = g.input("x", {43, 8});
  TensorId a = g.add1("relu", {x}, {}, "a");
  TensorId b = g.add1("exp", {a}, {}, "b");
  TensorId c = g.add1("sigmoid", {x}, {}, "c");
  g.keep(b);
  g.keep(c);
  std::mt19937 rng(17);
  HostTensor xv = scalehp::test::random_tensor({43, 8}, rng);
  VulkanBackend reuse(context(), g), keep_all(context(), g, options(true, false));
  CpuBackend cpu(g);
  for (Backend* be : {(Backend*)&reuse, (Backend*)&keep_all, (Backend*)&cpu}) {
    be->set_input("x", xv);
    be->run();
  }
  ASSERT_TRUE(reuse.range(c).overlaps(reuse.range(a)));
  EXPECT_EQ(reuse.sequence().barrier_before(), (std::vector<size_t>{1, 2}));  // RAW before b, WAR before c
  EXPECT_EQ(keep_all.sequence().barrier_before(), (std::vector<size_t>{1}));  // no reuse: only RAW
  for (const char* t : {"b", "c"})
    EXPECT_LE(scalehp::test::max_rel_error(reuse.read(t), cpu.read(t)), 1e-6) << t;
  EXPECT_THROW(reuse.read("a"), Error);  // overwritten by c
}

// No hands detected means tensors with a zero dimension: every op of this
// library accepts them on both backends and writes nothing.
TEST(Backends, ZeroRowTensorsRunOnBothBackends) {
  Graph g;
  std::mt19937 rng(19);
  TensorId x = g.input("x", {0, 256});
  TensorId w = g.weight("w", scalehp::test::random_tensor({64, 256}, rng));
  TensorId g1 = g.weight("g1", scalehp::test::random_tensor({64}, rng));
  TensorId h = g.add1("linear", {x, w, g1}, {{"act", "gelu"}}, "h");
  TensorId n = g.add1("layernorm", {h, g1, g1}, {}, "n");
  TensorId s = g.add1("softmax", {n}, {}, "s");
  TensorId e = g.add1("add", {g.add1("sigmoid", {s}, {}, "sg"), g1}, {}, "e");
  g.keep(e);
  for (bool vulkan : {false, true}) {
    std::unique_ptr<Backend> b;
    if (vulkan)
      b = std::make_unique<VulkanBackend>(context(), g);
    else
      b = std::make_unique<CpuBackend>(g);
    b->set_input("x", HostTensor({0, 256}));
    b->run();
    EXPECT_EQ(b->read("e").shape, (Shape{0, 64}));
  }
  EXPECT_THROW(scalehp::test::parity("layernorm", {{{3, 0}, {0}, {0}}}, 1e-5), InputError);
}
