#pragma once
// A one-line progress bar on stderr for long work: "label  [#####.....]  12/40
// 3.1 it/s  ETA 9s". Redrawn at most ten times a second; when stderr is not a
// terminal it prints a line at every tenth of the work instead. A total not known
// (kUnknown: a video that declares no frame count) shows as "12/?" with no ETA, and
// without a terminal a line at 1, 2, 4, 8, ... done.
#include <chrono>
#include <cstdio>
#include <string>

namespace scalehp {

class Progress {
 public:
  static constexpr long kUnknown = -1;
  Progress(std::string label, long total, std::string unit = "it");
  ~Progress();
  void step(long n = 1);
  // Corrects the total where it was an estimate (a video's declared frames), or
  // was not known.
  void set_total(long total);
  void finish();

 private:
  void draw(bool final);
  std::string label_, unit_;
  long total_, done_ = 0;
  int last_mark_ = -1;  // the tenth of the work, or the power of two, last printed
  bool tty_, finished_ = false;
  std::chrono::steady_clock::time_point start_, last_draw_;
};

}  // namespace scalehp
