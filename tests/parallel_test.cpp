// parallel_for: every index once, in the blocks of one partition, whether the
// helpers, the caller alone (nested, or while another thread holds the
// helpers) or a mix runs them; exceptions reach the caller; the helpers are
// started once.
#include "parallel.h"

#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <stdexcept>
#include <thread>
#include <vector>

using scalehp::cpu_threads;
using scalehp::parallel_for;

namespace {

// Counts how often each index of [0, n) was visited.
std::vector<int> visits(int64_t n, double work) {
  std::vector<std::atomic<int>> seen(static_cast<size_t>(n));
  parallel_for(n, work, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) ++seen[size_t(i)];
  });
  std::vector<int> out;
  for (auto& s : seen) out.push_back(s.load());
  return out;
}

}  // namespace

TEST(Parallel, EveryIndexOnceForAwkwardSizes) {
  for (int64_t n : {1, 2, 3, 7, 1000, 1001}) {
    for (double work : {1.0, 1e9}) {
      const std::vector<int> v = visits(n, work);
      for (int64_t i = 0; i < n; ++i)
        ASSERT_EQ(v[size_t(i)], 1) << "n " << n << " work " << work << " i " << i;
    }
  }
}

TEST(Parallel, HelpersAreStartedOnceAndReused) {
  for (int i = 0; i < 200; ++i) visits(64, 1e9);
  EXPECT_LE(scalehp::parallel_helpers_started(), cpu_threads() - 1);
}

TEST(Parallel, NestedCallsRunInlineAndAreComplete) {
  std::atomic<int64_t> sum{0};
  parallel_for(8, 1e9, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i)
      parallel_for(100, 1e9, [&](int64_t b2, int64_t e2) {
        for (int64_t j = b2; j < e2; ++j) sum += i * 100 + j;
      });
  });
  EXPECT_EQ(sum.load(), 799 * 800 / 2);
}

TEST(Parallel, AnExceptionReachesTheCallerAndTheHelpersStayUsable) {
  EXPECT_THROW(parallel_for(1000, 1e9,
                            [&](int64_t b, int64_t) {
                              if (b > 0 || cpu_threads() == 1) throw std::runtime_error("block failed");
                            }),
               std::runtime_error);
  const std::vector<int> v = visits(1000, 1e9);
  for (int x : v) ASSERT_EQ(x, 1);
}

TEST(Parallel, ConcurrentCallersEachGetEveryIndex) {
  std::vector<std::thread> callers;
  std::atomic<int> bad{0};
  for (int c = 0; c < 4; ++c)
    callers.emplace_back([&] {
      for (int r = 0; r < 50; ++r)
        for (int x : visits(513, 1e9)) bad += x != 1;
    });
  for (auto& t : callers) t.join();
  EXPECT_EQ(bad.load(), 0);
}

// A child made by fork() after the helpers started has none of them: its
// parallel_for runs inline instead of waiting for them forever.
TEST(Parallel, AForkedChildRunsInline) {
  visits(64, 1e9);  // the helpers are started
  const pid_t child = fork();
  ASSERT_GE(child, 0);
  if (child == 0) {
    alarm(20);  // a hang ends as a failure, not a stuck test
    const std::vector<int> v = visits(1000, 1e9);
    for (int x : v)
      if (x != 1) _exit(1);
    _exit(0);
  }
  int status = 0;
  ASSERT_EQ(waitpid(child, &status, 0), child);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << "child status " << status;
}
