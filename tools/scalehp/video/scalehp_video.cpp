// The video module (scalehp_video.h): cv::VideoCapture behind a C interface.
#include "scalehp_video.h"

#include <cstdlib>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <string>

struct scalehp_video {
  cv::VideoCapture cap;
  cv::Mat bgr, rgb, packet;
  bool mjpeg = false;
};

namespace {

// Whether the stream is Motion JPEG whose frames are whole JPEG files: AVI's MJPG, QuickTime's
// jpeg and mjpa (not mjpb, whose frames lack the JPEG markers).
bool jpeg_frames(double fourcc) {
  const int f = int(fourcc);
  const char tag[5] = {char(f & 0xff), char((f >> 8) & 0xff), char((f >> 16) & 0xff), char((f >> 24) & 0xff),
                       0};
  // "mjpe": what OpenCV reports where the container has no tag (Matroska V_MJPEG, a bare JPEG).
  for (const char* known : {"MJPG", "mjpg", "jpeg", "JPEG", "mjpa", "mjpe", "AVRn", "dmb1"})
    if (std::string(tag) == known) return true;
  return false;
}

}  // namespace

extern "C" {

scalehp_video* scalehp_video_open(const char* path) {
  // FFmpeg only, quiet: a file that does not open is then one line of the
  // tool's, not FFmpeg's messages plus GStreamer's warnings from OpenCV
  // trying its other back ends.
  setenv("OPENCV_FFMPEG_LOGLEVEL", "-8", 0);  // AV_LOG_QUIET
  auto* v = new scalehp_video;
  try {
    if (v->cap.open(path, cv::CAP_FFMPEG)) {
      // Packets as they are stored (CAP_PROP_FORMAT -1): each is a frame's JPEG.
      v->mjpeg = jpeg_frames(v->cap.get(cv::CAP_PROP_FOURCC)) && v->cap.set(cv::CAP_PROP_FORMAT, -1);
      return v;
    }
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

int scalehp_video_is_mjpeg(scalehp_video* v) { return v->mjpeg ? 1 : 0; }

const unsigned char* scalehp_video_next_jpeg(scalehp_video* v, long* size) {
  try {
    if (!v->mjpeg || !v->cap.read(v->packet) || v->packet.empty() || !v->packet.isContinuous())
      return nullptr;
  } catch (const cv::Exception&) {
    return nullptr;
  }
  *size = long(v->packet.total() * v->packet.elemSize());
  return v->packet.data;
}

int scalehp_video_rotation(scalehp_video* v) {
  const int r = int(v->cap.get(cv::CAP_PROP_ORIENTATION_META)) % 360;
  return r < 0 ? r + 360 : r;
}

void scalehp_video_close(scalehp_video* v) { delete v; }

}  // extern "C"
