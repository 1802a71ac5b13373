#pragma once
// The C interface of the video module (libscalehp_video.so): OpenCV's video
// decoding through FFmpeg. libopencv_videoio and the hundred libraries it
// brings (FFmpeg, GStreamer, ...) are loaded only when `scalehp infer` is
// given a video file (video.cpp): linked into the tool, resolving them took
// ~60 ms of CPU at every start of every command.
#ifdef __cplusplus
extern "C" {
#endif

typedef struct scalehp_video scalehp_video;

// Opens `path` through FFmpeg, with FFmpeg's log off unless the user set
// OPENCV_FFMPEG_LOGLEVEL. Null if it does not open.
scalehp_video* scalehp_video_open(const char* path);
// The frame count the container declares (0 or less: unknown or none). It is
// read from the header, and is off for many files (a truncated recording, an
// edited stream), in either direction.
long scalehp_video_frame_count(scalehp_video* v);
// Decodes every frame left without converting it, and returns how many there
// were: the count scalehp_video_next would give. `v` is then at its end.
long scalehp_video_count_frames(scalehp_video* v);
// Decodes the next frame as RGB: returns width·height·3 bytes, valid until
// the next call on `v`, and sets *width, *height; null past the end or on a
// frame that does not decode.
const unsigned char* scalehp_video_next(scalehp_video* v, int* width, int* height);

// Motion JPEG: each frame is one JPEG, which the tool decodes itself (with the engine's
// libjpeg reader: a damaged frame is refused, not concealed, and a frame of another size than
// the stream's first is its own size; OpenCV gave every frame the header's size, garbled).
// 1 if `v` is such a stream, opened to give its frames' bytes (scalehp_video_next_jpeg).
int scalehp_video_is_mjpeg(scalehp_video* v);
// The next frame's JPEG bytes, valid until the next call on `v`, their count in *size; null
// past the end.
const unsigned char* scalehp_video_next_jpeg(scalehp_video* v, long* size);
// The clockwise rotation, 0, 90, 180 or 270 degrees, that shows the frames upright (the
// container's display matrix), which scalehp_video_next applies and the JPEG bytes do not.
int scalehp_video_rotation(scalehp_video* v);
void scalehp_video_close(scalehp_video* v);

#ifdef __cplusplus
}
#endif
