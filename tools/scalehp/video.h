#pragma once
// Video files for `scalehp infer`, decoded by the video module
// (video/scalehp_video.h), which is loaded on the first video opened.
#include <string>

#include "image.h"

struct scalehp_video;

namespace scalehp::cli {

class VideoFile {
 public:
  // Throws InputError if `path` does not open, Error if the module cannot be
  // loaded (it lives next to the scalehp binary, or in ../lib/scalehp when installed).
  explicit VideoFile(const std::string& path);
  ~VideoFile();
  VideoFile(const VideoFile&) = delete;
  VideoFile& operator=(const VideoFile&) = delete;

  // The frame count the container declares (0 or less: unknown or none): an
  // estimate, which is off for many files in either direction.
  long frame_count() const;
  // The frames that decode, counted by decoding them all; the video is then
  // at its end.
  long count_frames();
  // The next frame; false past the end or on a frame that does not decode. A Motion JPEG
  // frame is decoded as a JPEG file is (decode_image): one that does not decode throws
  // InputError naming it (PATH#N), and the next call reads the frame after it.
  bool next(RgbImage* frame);

 private:
  scalehp_video* video_ = nullptr;
  std::string path_;
  long read_ = 0;  // frames read so far
};

}  // namespace scalehp::cli
