#pragma once
// Splits [0, n) into one contiguous block per hardware thread and runs
// fn(begin, end) on each, in parallel when the work is worth a thread.
// The CPU backend uses it instead of OpenMP: libgomp's spin-waiting threads
// would steal the cores that lavapipe's threads need in the same process.
#include <algorithm>
#include <cstdint>
#include <functional>
#include <thread>
#include <vector>

namespace scalehp {

inline unsigned cpu_threads() { return std::max(1u, std::thread::hardware_concurrency()); }

// `work` is an estimate of the operations in [0, n); below ~2M it runs inline.
inline void parallel_for(int64_t n, double work, const std::function<void(int64_t, int64_t)>& fn) {
  const int64_t t = std::min<int64_t>(cpu_threads(), n);
  if (t <= 1 || work < 2e6) {
    fn(0, n);
    return;
  }
  std::vector<std::thread> pool;
  const int64_t step = (n + t - 1) / t;
  for (int64_t b = step; b < n; b += step) pool.emplace_back(fn, b, std::min(n, b + step));
  fn(0, std::min(n, step));
  for (auto& th : pool) th.join();
}

}  // namespace scalehp
