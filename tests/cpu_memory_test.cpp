// keep_freed_memory_for_reuse: blocks freed by one run are reused by the next
// without page faults; the CPU backend's memory reuse by lifetime.
#include <gtest/gtest.h>
#include <sys/resource.h>

#include <cmath>
#include <cstring>
#include <memory>
#include <random>
#include <vector>

#include "backend_cpu.h"
#include "error.h"

namespace {

long minor_faults() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_minflt;
}

// One "run": a few temporaries of about a MiB, written and freed, as an op's
// reference makes them.
void run_once() {
  std::vector<std::unique_ptr<char[]>> blocks;
  for (size_t kib : {900, 1100, 950, 3000}) {
    blocks.emplace_back(new char[kib << 10]);
    std::memset(blocks.back().get(), 1, kib << 10);
  }
}

}  // namespace

TEST(CpuMemory, FreedTemporariesAreReusedWithoutPageFaults) {
#if defined(__GLIBC__)
  ASSERT_TRUE(scalehp::keep_freed_memory_for_reuse());
  run_once();  // the heap grows once
  const long before = minor_faults();
  for (int i = 0; i < 20; ++i) run_once();
  // 20 runs touch 20 x 5.9 MiB, ~30000 pages; reused, they fault none.
  EXPECT_LT(minor_faults() - before, 300);
#else
  EXPECT_FALSE(scalehp::keep_freed_memory_for_reuse());
#endif
}

namespace scalehp {
namespace {

// A chain of eight same-sized intermediates and a side branch of another size:
// without keep_all, the chain's tensors take turns in a few buffers.
Graph chain_graph() {
  Graph g;
  TensorId x = g.input("x", {300, 43});
  TensorId t = x;
  for (int i = 0; i < 8; ++i)
    t = g.add1(i % 2 ? "relu" : "exp", {g.add1("mul", {t, x})}, {}, "t" + std::to_string(i));
  const TensorId side = g.add1("sigmoid", {g.add1("reshape", {t}, {{"shape", "43,300"}}, "r")}, {}, "side");
  g.keep(g.add1("add", {t, x}, {}, "out"));
  g.keep(side);
  return g;
}

TEST(CpuBackendReuse, SameBitsInLessMemoryAndReusedTensorsAreNotRead) {
  const Graph g = chain_graph();
  std::mt19937 rng(11);
  std::uniform_real_distribution<float> u(-1.f, 1.f);
  HostTensor x({300, 43});
  for (int64_t i = 0; i < x.numel(); ++i) x.f32()[i] = u(rng);
  CpuBackend all(g);
  CpuBackend reuse(g, CpuOptions{false});
  for (CpuBackend* b : {&all, &reuse}) b->set_input("x", x);
  all.run();
  for (int run = 0; run < 3; ++run) {  // later runs take their buffers from the pool
    reuse.run();
    for (const char* name : {"out", "side", "x"}) {
      const HostTensor a = all.read(name), b = reuse.read(name);
      ASSERT_EQ(a.nbytes(), b.nbytes()) << name;
      EXPECT_EQ(std::memcmp(a.bytes.data(), b.bytes.data(), a.nbytes()), 0) << name << " run " << run;
    }
  }
  EXPECT_EQ(all.activation_bytes(), all.total_activation_bytes());
  // 18 intermediates of 300 x 43 floats (and a kept one of 43 x 300): a
  // handful live at once.
  EXPECT_LE(reuse.activation_bytes(), 5u * 300 * 43 * 4);
  EXPECT_EQ(reuse.total_activation_bytes(), all.total_activation_bytes());
  EXPECT_NO_THROW(all.read("t3"));
  try {
    reuse.read("t3");
    ADD_FAILURE() << "read a reused intermediate";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("keep_all"), std::string::npos) << e.what();
  }
}

// A freed block serves a smaller tensor if it is at most twice its size: c
// [90,64] takes a's [100,64] block, e [10,64] takes none of the freed ones.
TEST(CpuBackendReuse, ASmallerTensorTakesAFreedBlockAtMostTwiceItsSize) {
  Graph g;
  const TensorId x = g.input("x", {100, 64});
  const TensorId a = g.add1("exp", {x}, {}, "a");
  const TensorId b = g.add1("slice", {a}, {{"axis", "0"}, {"start", "0"}, {"length", "90"}}, "b");
  const TensorId c = g.add1("relu", {b}, {}, "c");
  const TensorId d = g.add1("slice", {c}, {{"axis", "0"}, {"start", "3"}, {"length", "10"}}, "d");
  g.keep(g.add1("exp", {d}, {}, "e"));
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> u(-1.f, 1.f);
  HostTensor xv({100, 64});
  for (int64_t i = 0; i < xv.numel(); ++i) xv.f32()[i] = u(rng);
  CpuBackend all(g), reuse(g, CpuOptions{false});
  for (CpuBackend* be : {&all, &reuse}) {
    be->set_input("x", xv);
    be->run();
  }
  EXPECT_EQ(all.read("e").bytes, reuse.read("e").bytes);
  // a, b, d and e: c needs no storage of its own (exact sizes would hold 76800).
  EXPECT_EQ(reuse.activation_bytes(), uint64_t(4) * (6400 + 5760 + 640 + 640));
  reuse.run();  // a second run allocates nothing more
  EXPECT_EQ(reuse.activation_bytes(), uint64_t(4) * (6400 + 5760 + 640 + 640));
  EXPECT_EQ(all.read("e").bytes, reuse.read("e").bytes);
}

}  // namespace
}  // namespace scalehp

// Large tensors are 2 MiB-aligned (and marked for transparent huge pages, a
// hint the kernel may not take, so only the alignment is checked); small ones
// keep kTensorAlignment. Both round-trip their bytes through copies and moves.
TEST(CpuMemory, LargeTensorsAreAlignedForHugePages) {
  for (int64_t floats :
       {int64_t(1), int64_t(255), int64_t(1) << 20, (int64_t(5) << 20) / 4 + 3, int64_t(1) << 24}) {
    scalehp::HostTensor t({floats});
    const uintptr_t at = reinterpret_cast<uintptr_t>(t.bytes.data());
    EXPECT_EQ(at % scalehp::kTensorAlignment, 0u) << floats;
    if (floats * 4 >= (int64_t(4) << 20)) {
      EXPECT_EQ(at % (uintptr_t(2) << 20), 0u) << floats;
    }
    t.fill(1.5f);
    scalehp::HostTensor copy = t, moved = std::move(copy);
    EXPECT_EQ(moved.f32()[floats - 1], 1.5f);
    EXPECT_EQ(std::memcmp(moved.bytes.data(), t.bytes.data(), t.nbytes()), 0);
  }
}
