#include "parallel.h"

#include <unistd.h>

#include <atomic>
#include <condition_variable>
#include <exception>
#include <mutex>
#include <vector>

namespace scalehp {
namespace {

thread_local bool t_in_parallel = false;

// cpu_threads() - 1 helpers; a call hands them blocks 1..t-1 and runs block 0.
class Helpers {
 public:
  // Never destroyed: helpers blocked on the condition variable end with the
  // process, and no static destructor can find them gone.
  static Helpers& get() {
    static Helpers* h = new Helpers;
    return *h;
  }
  // The process that started the helpers: a child made by fork() has none.
  const pid_t owner = getpid();
  std::mutex busy;  // one parallel_for at a time owns the helpers

  // Runs block(i) for i in [1, blocks) on the helpers; the caller runs 0 and
  // waits here. The first exception thrown by a block is rethrown.
  void run(int64_t blocks, const std::function<void(int64_t)>& block) {
    {
      std::lock_guard<std::mutex> lock(m_);
      while (int64_t(threads_.size()) < blocks - 1) threads_.emplace_back([this] { loop(); });
      job_ = &block;
      next_ = 1;
      end_ = blocks;
      pending_ = blocks - 1;
      error_ = nullptr;
      ++generation_;
    }
    wake_.notify_all();
    std::exception_ptr first;
    try {
      block(0);
    } catch (...) {
      first = std::current_exception();
    }
    std::unique_lock<std::mutex> lock(m_);
    done_.wait(lock, [this] { return pending_ == 0; });
    job_ = nullptr;
    if (!first) first = error_;
    lock.unlock();
    if (first) std::rethrow_exception(first);
  }
  unsigned started() {
    std::lock_guard<std::mutex> lock(m_);
    return unsigned(threads_.size());
  }

 private:
  void loop() {
    t_in_parallel = true;
    uint64_t seen = 0;
    std::unique_lock<std::mutex> lock(m_);
    for (;;) {
      wake_.wait(lock, [&] { return generation_ != seen && job_ && next_ < end_; });
      seen = generation_;
      while (job_ && next_ < end_) {
        const int64_t i = next_++;
        const std::function<void(int64_t)>* job = job_;
        lock.unlock();
        std::exception_ptr e;
        try {
          (*job)(i);
        } catch (...) {
          e = std::current_exception();
        }
        lock.lock();
        if (e && !error_) error_ = e;
        if (--pending_ == 0) done_.notify_one();
      }
    }
  }

  std::mutex m_;
  std::condition_variable wake_, done_;
  std::vector<std::thread> threads_;
  const std::function<void(int64_t)>* job_ = nullptr;
  int64_t next_ = 0, end_ = 0, pending_ = 0;
  uint64_t generation_ = 0;
  std::exception_ptr error_;
};

}  // namespace

void parallel_for(int64_t n, double work, const std::function<void(int64_t, int64_t)>& fn) {
  const int64_t t = std::min<int64_t>(cpu_threads(), n);
  if (t <= 1 || work < 2e6) {
    fn(0, n);
    return;
  }
  const int64_t step = (n + t - 1) / t;
  const int64_t blocks = (n + step - 1) / step;
  auto block = [&](int64_t i) { fn(i * step, std::min(n, (i + 1) * step)); };
  Helpers& h = Helpers::get();
  std::unique_lock<std::mutex> owner(h.busy, std::try_to_lock);
  if (t_in_parallel || !owner.owns_lock() || getpid() != h.owner) {
    for (int64_t i = 0; i < blocks; ++i) block(i);
    return;
  }
  t_in_parallel = true;
  try {
    h.run(blocks, block);
  } catch (...) {
    t_in_parallel = false;
    throw;
  }
  t_in_parallel = false;
}

unsigned parallel_helpers_started() { return Helpers::get().started(); }

}  // namespace scalehp
