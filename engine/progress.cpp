#include "progress.h"

#include <unistd.h>

#include <algorithm>

#include "number_text.h"

namespace scalehp {

Progress::Progress(std::string label, long total, std::string unit)
    : label_(std::move(label)),
      unit_(std::move(unit)),
      total_(total == kUnknown ? kUnknown : std::max(0L, total)),
      tty_(isatty(2)) {
  start_ = last_draw_ = std::chrono::steady_clock::now();
}

Progress::~Progress() { finish(); }

void Progress::step(long n) {
  done_ += n;
  const auto now = std::chrono::steady_clock::now();
  if (tty_ ? now - last_draw_ >= std::chrono::milliseconds(100) : true) draw(false);
}

void Progress::set_total(long total) { total_ = total == kUnknown ? kUnknown : std::max(0L, total); }

void Progress::finish() {
  if (finished_) return;
  finished_ = true;
  draw(true);
}

void Progress::draw(bool final) {
  const auto now = std::chrono::steady_clock::now();
  const double secs = std::chrono::duration<double>(now - start_).count();
  const double rate = secs > 0 ? done_ / secs : 0;
  const bool known = total_ != kUnknown;
  const double frac = !known ? (final ? 1.0 : 0.0) : total_ > 0 ? std::min(1.0, double(done_) / total_) : 1.0;
  if (!tty_) {
    int mark = int(frac * 10);
    if (!known)  // the number of bits of done_: a new one at 1, 2, 4, 8, ...
      for (mark = 0; mark < 62 && (1L << mark) <= done_;) ++mark;
    if (!final && mark == last_mark_) return;
    last_mark_ = mark;
  }
  last_draw_ = now;
  constexpr int kWidth = 28;
  std::string bar(size_t(frac * kWidth + 0.5), '#');
  bar.resize(kWidth, '.');
  const double eta = rate > 0 ? std::max(0L, total_ - done_) / rate : 0;
  const std::string time = final   ? "took " + format_fixed(secs, 0) + "s"
                           : known ? "ETA " + format_fixed(eta, 0) + "s"
                                   : "ETA ?";
  const std::string line = std::string(tty_ ? "\r" : "") + label_ + "  [" + bar + "]  " +
                           std::to_string(done_) + "/" + (known ? std::to_string(total_) : "?") + "  " +
                           format_fixed(rate, 1) + " " + unit_ + "/s  " + time +
                           (tty_ && !final ? "   " : "\n");
  std::fputs(line.c_str(), stderr);
  std::fflush(stderr);
}

}  // namespace scalehp
