#pragma once
// Splits [0, n) into one contiguous block per hardware thread and runs
// fn(begin, end) on each, in parallel when the work is worth a thread.
// The CPU backend uses it instead of OpenMP: libgomp's spin-waiting threads
// would steal the cores that lavapipe's threads need in the same process.
// The helper threads are made once and sleep on a condition variable between
// calls (a thread per call cost ~50 us, 44 times per inference).
#include <algorithm>
#include <cstdint>
#include <functional>
#include <thread>

namespace scalehp {

inline unsigned cpu_threads() { return std::max(1u, std::thread::hardware_concurrency()); }

// `work` is an estimate of the operations in [0, n); below ~2M it runs inline,
// as it does when called from inside another parallel_for, while another
// thread's parallel_for holds the helpers, or in a child made by fork() (which
// has no helpers). The blocks, and so the results, do not depend on which of
// these happens.
void parallel_for(int64_t n, double work, const std::function<void(int64_t, int64_t)>& fn);

// Helper threads started so far (they are started at the first parallel call).
unsigned parallel_helpers_started();

}  // namespace scalehp
