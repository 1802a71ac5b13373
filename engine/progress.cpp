#include "progress.h"

#include <unistd.h>

#include <algorithm>

#include "number_text.h"

namespace scalehp {

Progress::Progress(std::string label, long total, std::string unit)
    : label_(std::move(label)), unit_(std::move(unit)), total_(std::max(0L, total)), tty_(isatty(2)) {
  start_ = last_draw_ = std::chrono::steady_clock::now();
}

Progress::~Progress() { finish(); }

void Progress::step(long n) {
  done_ += n;
  const auto now = std::chrono::steady_clock::now();
  if (tty_ ? now - last_draw_ >= std::chrono::milliseconds(100) : true) draw(false);
}

void Progress::set_total(long total) { total_ = std::max(0L, total); }

void Progress::finish() {
  if (finished_) return;
  finished_ = true;
  draw(true);
}

void Progress::draw(bool final) {
  const auto now = std::chrono::steady_clock::now();
  const double secs = std::chrono::duration<double>(now - start_).count();
  const double rate = secs > 0 ? done_ / secs : 0;
  const double frac = total_ > 0 ? std::min(1.0, double(done_) / total_) : 1.0;
  if (!tty_) {
    const int decile = int(frac * 10);
    if (!final && decile == last_decile_) return;
    last_decile_ = decile;
  }
  last_draw_ = now;
  constexpr int kWidth = 28;
  std::string bar(size_t(frac * kWidth + 0.5), '#');
  bar.resize(kWidth, '.');
  const double eta = rate > 0 ? std::max(0L, total_ - done_) / rate : 0;
  const std::string line = std::string(tty_ ? "\r" : "") + label_ + "  [" + bar + "]  " +
                           std::to_string(done_) + "/" + std::to_string(total_) + "  " +
                           format_fixed(rate, 1) + " " + unit_ + "/s  " + (final ? "took " : "ETA ") +
                           format_fixed(final ? secs : eta, 0) + "s" + (tty_ && !final ? "   " : "\n");
  std::fputs(line.c_str(), stderr);
  std::fflush(stderr);
}

}  // namespace scalehp
