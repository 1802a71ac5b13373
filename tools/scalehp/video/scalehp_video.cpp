// The video module (scalehp_video.h): cv::VideoCapture behind a C interface.
#include "scalehp_video.h"

#include <cstdlib>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

struct scalehp_video {
  cv::VideoCapture cap;
  cv::Mat bgr, rgb;
};

extern "C" {

scalehp_video* scalehp_video_open(const char* path) {
  // FFmpeg only, quiet: a file that does not open is then one line of the
  // tool's, not FFmpeg's messages plus GStreamer's warnings from OpenCV
  // trying its other back ends.
  setenv("OPENCV_FFMPEG_LOGLEVEL", "-8", 0);  // AV_LOG_QUIET
  auto* v = new scalehp_video;
  try {
    if (v->cap.open(path, cv::CAP_FFMPEG)) return v;
  } catch (const cv::Exception&) {
  }
  delete v;
  return nullptr;
}

long scalehp_video_frame_count(scalehp_video* v) { return long(v->cap.get(cv::CAP_PROP_FRAME_COUNT)); }

long scalehp_video_count_frames(scalehp_video* v) {
  long n = 0;
  try {
    while (v->cap.grab()) ++n;
  } catch (const cv::Exception&) {
  }
  return n;
}

const unsigned char* scalehp_video_next(scalehp_video* v, int* width, int* height) {
  try {
    if (!v->cap.read(v->bgr) || v->bgr.empty() || v->bgr.type() != CV_8UC3) return nullptr;
    cv::cvtColor(v->bgr, v->rgb, cv::COLOR_BGR2RGB);
  } catch (const cv::Exception&) {
    return nullptr;
  }
  *width = v->rgb.cols;
  *height = v->rgb.rows;
  return v->rgb.isContinuous() ? v->rgb.data : nullptr;
}

void scalehp_video_close(scalehp_video* v) { delete v; }

}  // extern "C"
