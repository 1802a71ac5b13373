// keep_freed_memory_for_reuse: blocks freed by one run are reused by the next
// without page faults.
#include <gtest/gtest.h>
#include <sys/resource.h>

#include <cstring>
#include <memory>
#include <vector>

#include "backend_cpu.h"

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
