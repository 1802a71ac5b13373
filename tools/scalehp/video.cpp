#include "video.h"

#include <dlfcn.h>
#include <sys/stat.h>

#include <cerrno>
#include <filesystem>
#include <opencv2/core.hpp>
#include <string>
#include <utility>
#include <vector>

#include "error.h"
#include "model_cli.h"
#include "video/scalehp_video.h"

namespace scalehp::cli {
namespace {

namespace fs = std::filesystem;

struct Module {
  decltype(&scalehp_video_open) open = nullptr;
  decltype(&scalehp_video_frame_count) frame_count = nullptr;
  decltype(&scalehp_video_count_frames) count_frames = nullptr;
  decltype(&scalehp_video_next) next = nullptr;
  decltype(&scalehp_video_close) close = nullptr;
  decltype(&scalehp_video_is_mjpeg) is_mjpeg = nullptr;
  decltype(&scalehp_video_next_jpeg) next_jpeg = nullptr;
  decltype(&scalehp_video_rotation) rotation = nullptr;
};

const Module& module() {
  static const Module m = [] {
    const char* kName = "libscalehp_video.so";
    const fs::path dir = binary_dir();
    std::string tried, why;
    for (const fs::path& p : {dir / kName, dir / ".." / "lib" / "scalehp" / kName}) {
      tried += (tried.empty() ? "" : ", ") + p.string();
      if (void* h = dlopen(p.c_str(), RTLD_NOW | RTLD_LOCAL)) {
        Module mod;
        mod.open = reinterpret_cast<decltype(mod.open)>(dlsym(h, "scalehp_video_open"));
        mod.frame_count = reinterpret_cast<decltype(mod.frame_count)>(dlsym(h, "scalehp_video_frame_count"));
        mod.count_frames =
            reinterpret_cast<decltype(mod.count_frames)>(dlsym(h, "scalehp_video_count_frames"));
        mod.next = reinterpret_cast<decltype(mod.next)>(dlsym(h, "scalehp_video_next"));
        mod.close = reinterpret_cast<decltype(mod.close)>(dlsym(h, "scalehp_video_close"));
        mod.is_mjpeg = reinterpret_cast<decltype(mod.is_mjpeg)>(dlsym(h, "scalehp_video_is_mjpeg"));
        mod.next_jpeg = reinterpret_cast<decltype(mod.next_jpeg)>(dlsym(h, "scalehp_video_next_jpeg"));
        mod.rotation = reinterpret_cast<decltype(mod.rotation)>(dlsym(h, "scalehp_video_rotation"));
        if (mod.open && mod.frame_count && mod.count_frames && mod.next && mod.close && mod.is_mjpeg &&
            mod.next_jpeg && mod.rotation)
          return mod;
        why = p.string() + " lacks the module's functions";
        dlclose(h);
      } else if (fs::exists(p)) {
        why = dlerror();
      }
    }
    throw Error("video input needs the video module " + std::string(kName) +
                ", which does not load (looked for " + tried + ")" + (why.empty() ? "" : ": " + why));
  }();
  return m;
}

}  // namespace

VideoFile::VideoFile(const std::string& path) : path_(path) {
  struct stat st;
  if (::stat(path.c_str(), &st) != 0) {  // FFmpeg would say only that it does not open
    const int err = errno;
    throw InputError(path + ": cannot open the video" + system_reason(err));
  }
  video_ = module().open(path.c_str());
  if (!video_) throw InputError(path + ": cannot open the video");
}

VideoFile::~VideoFile() {
  if (video_) module().close(video_);
}

long VideoFile::frame_count() const { return module().frame_count(video_); }

long VideoFile::count_frames() { return module().count_frames(video_); }

bool VideoFile::next(RgbImage* frame) {
  if (module().is_mjpeg(video_)) {
    long size = 0;
    const unsigned char* jpeg = module().next_jpeg(video_, &size);
    if (!jpeg) return false;
    const std::string label = path_ + "#" + std::to_string(read_++);
    RgbImage img = decode_image(std::vector<uint8_t>(jpeg, jpeg + size), label);
    if (const int turn = module().rotation(video_); turn == 90 || turn == 180 || turn == 270) {
      // as OpenCV turns the frames it decodes
      cv::Mat m(img.height, img.width, CV_8UC3, img.rgb.data()), upright;
      cv::rotate(m, upright,
                 turn == 90    ? cv::ROTATE_90_CLOCKWISE
                 : turn == 180 ? cv::ROTATE_180
                               : cv::ROTATE_90_COUNTERCLOCKWISE);
      img.width = upright.cols;
      img.height = upright.rows;
      img.rgb.assign(upright.data, upright.data + upright.total() * 3);
    }
    *frame = std::move(img);
    return true;
  }
  ++read_;
  int w = 0, h = 0;
  const unsigned char* rgb = module().next(video_, &w, &h);
  if (!rgb) return false;
  frame->width = w;
  frame->height = h;
  frame->rgb.assign(rgb, rgb + size_t(w) * size_t(h) * 3);
  return true;
}

}  // namespace scalehp::cli
