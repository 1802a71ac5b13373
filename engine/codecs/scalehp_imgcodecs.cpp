#include "scalehp_imgcodecs.h"

#include <algorithm>
#include <cstring>
#include <opencv2/imgcodecs.hpp>
#include <string>

namespace {

int failed(const cv::Exception& e, char* err, size_t err_size) {
  if (err_size > 0) {
    const size_t n = std::min(e.err.size(), err_size - 1);
    std::memcpy(err, e.err.data(), n);
    err[n] = '\0';
  }
  return 0;
}

}  // namespace

extern "C" int scalehp_imgcodecs_decode(const unsigned char* bytes, size_t size, void* out, char* err,
                                        size_t err_size) {
  try {
    const cv::Mat raw(1, static_cast<int>(size), CV_8UC1, const_cast<unsigned char*>(bytes));
    *static_cast<cv::Mat*>(out) = cv::imdecode(raw, cv::IMREAD_UNCHANGED);
    return 1;
  } catch (const cv::Exception& e) {
    return failed(e, err, err_size);
  }
}

extern "C" int scalehp_imgcodecs_read(const char* path, void* out, char* err, size_t err_size) {
  try {
    *static_cast<cv::Mat*>(out) = cv::imread(path, cv::IMREAD_UNCHANGED);
    return 1;
  } catch (const cv::Exception& e) {
    return failed(e, err, err_size);
  }
}
