#include "scalehp_imgcodecs.h"

#include <algorithm>
#include <cstring>
#include <iostream>
#include <opencv2/imgcodecs.hpp>
#include <regex>
#include <string>

namespace {

void copy_to(const std::string& s, char* err, size_t err_size) {
  if (err_size == 0) return;
  const size_t n = std::min(s.size(), err_size - 1);
  std::memcpy(err, s.data(), n);
  err[n] = '\0';
}

// std::cerr's buffer, put in front of the one it had the first time a decode ran,
// and left there: text that a thread writes while it decodes (`held` set) is held
// for that decode, and every other thread's goes straight on. Swapping std::cerr's
// buffer for each decode, as this did, took every thread's writes to std::cerr
// while it lasted: an application's log lines became an image's "reason" or were
// lost.
class ThreadHeldCerr : public std::streambuf {
 public:
  // The buffer, installed on first use. An application that later gives std::cerr a
  // buffer of its own gets OpenCV's lines there, and the errors no reason.
  static ThreadHeldCerr* get() {
    static ThreadHeldCerr* const buf = [] {
      auto* b = new ThreadHeldCerr(std::cerr.rdbuf());  // for the process's life, as std::cerr
      std::cerr.rdbuf(b);
      return b;
    }();
    return std::cerr.rdbuf() == buf ? buf : nullptr;
  }
  static thread_local std::string* held;  // this thread's decode's text, or null

 protected:
  int_type overflow(int_type c) override {
    if (traits_type::eq_int_type(c, traits_type::eof())) return traits_type::not_eof(c);
    if (held) {
      held->push_back(traits_type::to_char_type(c));
      return c;
    }
    return next_ ? next_->sputc(traits_type::to_char_type(c)) : traits_type::eof();
  }
  std::streamsize xsputn(const char* s, std::streamsize n) override {
    if (held) {
      held->append(s, size_t(n));
      return n;
    }
    return next_ ? next_->sputn(s, n) : 0;
  }
  int sync() override { return held || !next_ ? 0 : next_->pubsync(); }

 private:
  explicit ThreadHeldCerr(std::streambuf* next) : next_(next) {}
  std::streambuf* const next_;
};
thread_local std::string* ThreadHeldCerr::held = nullptr;

// What OpenCV's imread/imdecode write to std::cerr while they run. Where a
// decoder throws, they catch it and print "imread_('PATH'): can't read
// header: WHAT" there rather than raise it, PATH being the /proc/self/fd name
// of the engine's temporary copy: a stray line before the engine's own error.
// Held here, it becomes that error's reason; only the decoding thread's text is.
class CerrCapture {
 public:
  CerrCapture() {
    if (ThreadHeldCerr::get()) ThreadHeldCerr::held = &text_;
  }
  ~CerrCapture() { ThreadHeldCerr::held = nullptr; }
  CerrCapture(const CerrCapture&) = delete;
  CerrCapture& operator=(const CerrCapture&) = delete;

  // The decoder's complaint where `img` came out empty (reason()); else the
  // text goes on to std::cerr, where OpenCV meant it to go.
  void finish(const cv::Mat& img, char* err, size_t err_size) {
    ThreadHeldCerr::held = nullptr;
    if (text_.empty()) return;
    if (img.empty())
      copy_to(reason(text_.substr(0, text_.find('\n'))), err, err_size);  // the first complaint
    else
      std::cerr << text_ << std::flush;
    text_.clear();
  }

 private:
  // One of OpenCV's lines, shorn of what names OpenCV's code rather than the
  // file: "imread_('/proc/self/fd/3'): can't read data: OpenCV(4.6.0)
  // .../rgbe.cpp:88: error: (-2:Unspecified error) RGBE read error in function
  // 'rgbe_error'" is "can't read data: RGBE read error"; "[ERROR:0@0.125]
  // global .../grfmt_jpeg2000_openjpeg.cpp (299) errorLogCallback
  // OpenJPEG2000: Invalid box size" is "OpenJPEG2000: Invalid box size"; a
  // final "unknown exception" goes.
  static std::string reason(std::string s) {
    static const std::regex call(R"(^im(read|decode)_\('.*'\): )");
    static const std::regex log(R"(^\[[A-Z]+:[^\]]*\] \S+ \S+ \(\d+\) \S+ )");
    static const std::regex exception(R"(OpenCV\([^)]*\) \S+: error: \([^)]*\) (.*) in function '[^']*'$)");
    static const std::regex unknown(R"(: unknown exception$)");
    s = std::regex_replace(s, call, "");
    s = std::regex_replace(s, log, "");
    s = std::regex_replace(s, exception, "$1");
    s = std::regex_replace(s, unknown, "");
    while (!s.empty() && s.back() == ' ') s.pop_back();
    return s;
  }

  std::string text_;
};

template <class Decode>
int run(Decode decode, void* out, char* err, size_t err_size) {
  if (err_size > 0) err[0] = '\0';
  cv::Mat& img = *static_cast<cv::Mat*>(out);
  CerrCapture cerr;
  try {
    img = decode();
  } catch (const cv::Exception& e) {
    cerr.finish(cv::Mat(), nullptr, 0);
    copy_to(e.err, err, err_size);
    return 0;
  }
  cerr.finish(img, err, err_size);
  return 1;
}

}  // namespace

extern "C" int scalehp_imgcodecs_decode(const unsigned char* bytes, size_t size, void* out, char* err,
                                        size_t err_size) {
  return run(
      [&] {
        const cv::Mat raw(1, static_cast<int>(size), CV_8UC1, const_cast<unsigned char*>(bytes));
        return cv::imdecode(raw, cv::IMREAD_UNCHANGED);
      },
      out, err, err_size);
}

extern "C" int scalehp_imgcodecs_read(const char* path, void* out, char* err, size_t err_size) {
  return run([&] { return cv::imread(path, cv::IMREAD_UNCHANGED); }, out, err, err_size);
}
