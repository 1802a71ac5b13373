#pragma once
// Images in, network input out (SPEC §2): decoding with every kind of bad file
// refused by name, the long-edge resize, ImageNet normalization, and the
// intrinsics of the resized image under the pixel-centre convention.
#include <cstdint>
#include <string>
#include <vector>

#include "solver.h"  // Intrinsics<T>

namespace scalehp {

// 8-bit RGB, row-major, interleaved.
struct RgbImage {
  int width = 0;
  int height = 0;
  std::vector<uint8_t> rgb;  // width * height * 3
};

// Images with more pixels than this are refused: the network never needs them
// (it resizes to a long edge of at most a few thousand pixels) and decoding one
// would take gigabytes.
constexpr int64_t kMaxImagePixels = 100'000'000;
// Nor a side longer than this, OpenCV's own limit on one (its default; the
// pixel limit leaves the other side under 96 pixels then).
constexpr int64_t kMaxImageSide = int64_t(1) << 20;

struct DecodeNotes {
  std::vector<std::string> conversions;  // e.g. "16-bit samples scaled to 8 bits"
};

// Refuses an image size that is not positive, or is over kMaxImagePixels or kMaxImageSide
// (InputError naming `label`).
void check_image_size(int width, int height, const std::string& label);
// Refuses an image of a size check_image_size refuses, or whose buffer does not hold exactly
// width * height * 3 bytes (InputError naming `label`). preprocess(), Engine::run and
// draw_overlay check every image they are given so.
void check_image(const RgbImage& image, const std::string& label);

// Decodes JPEG with libjpeg and PNG with libpng (OpenCV's pixels, to the bit,
// and nothing printed), and BMP, WebP, TIFF, ... with OpenCV. A JPEG whose data
// libjpeg warns about (damaged entropy-coded data, which decodes to grey or
// garbled blocks) is refused with libjpeg's first warning, and a PNG libpng
// cannot decode with libpng's reason. Grayscale is replicated to RGB, an
// alpha channel is dropped, 16-bit and float samples are scaled to 8 bits, and
// the EXIF orientation of a JPEG or PNG is applied (each said in `notes`), so
// that K is in the pixels of the image as viewers show it. Missing, empty,
// corrupt or truncated files, images with no pixels and images over
// kMaxImagePixels or kMaxImageSide throw InputError naming `label`. Formats
// that OpenCV reads only from a file (PFM, Radiance HDR, Sun raster, OpenEXR)
// are decoded from a copy in $TMPDIR (or /tmp), with no name where its file
// system allows and removed however the decoding ends otherwise; where no copy
// can be written, Error.
RgbImage decode_image(const std::vector<uint8_t>& bytes, const std::string& label, DecodeNotes* notes = nullptr);
RgbImage load_image(const std::string& path, DecodeNotes* notes = nullptr);

// The width and height an image file's header declares, read without decoding
// it, for PNG, JPEG, BMP, WebP, TIFF (its first image), PNM, PFM, Sun raster,
// Radiance HDR, JPEG 2000 and OpenEXR (decode_image reads them first, to refuse
// a huge image or one with no pixels before decoding it);
// false for other formats and for a header that is cut short or malformed. The
// file may still fail to decode.
bool peek_image_size(const std::vector<uint8_t>& bytes, int64_t* width, int64_t* height);

// The kind of video container `bytes` (a file's start: 400 bytes are enough)
// hold, by its signature ("an MP4/QuickTime video", "an AVI video", "an MPEG
// transport stream", ...), or null. decode_image refuses such bytes by that
// name; `scalehp infer` reads a file so named as a video whatever its extension.
const char* video_format(const std::vector<uint8_t>& bytes);

// Focal lengths a run accepts, in long edges of its image (a view of 169° to 0.57°
// across it), and the largest pixel aspect fx/fy either way.
constexpr double kMinFocalPerLongEdge = 0.05;
constexpr double kMaxFocalPerLongEdge = 100.0;
constexpr double kMaxPixelAspect = 4.0;

// Refuses non-finite or non-positive focal lengths, focal lengths or a pixel
// aspect outside the bounds above, and a principal point that lies absurdly far
// outside the image (more than one image size beyond its border), naming `label`.
void check_intrinsics(const Intrinsics<double>& K, int width, int height, const std::string& label);

// The network input: CHW float32, ImageNet-normalized, resized so that the long
// edge is `long_edge` (OpenCV's INTER_LINEAR on the 8-bit image, as the Python
// reference does, then the 8-bit values divided by 255 and normalized in float).
struct NetworkInput {
  int width = 0;
  int height = 0;
  std::vector<float> chw;  // 3 * height * width
  double scale_x = 1, scale_y = 1;  // resized / original size per axis
};

// No model's input is larger than this (model_config refuses a longer input.long_edge).
constexpr int kMaxLongEdge = 8192;

// Size of the resized image: the long edge becomes `long_edge`, the short edge
// keeps the aspect ratio (rounded to the nearest pixel, at least 1). InputError for
// a size check_image_size refuses or a long edge outside 1..kMaxLongEdge.
void resized_size(int width, int height, int long_edge, int* out_width, int* out_height);
NetworkInput preprocess(const RgbImage& image, int long_edge);

// Intrinsics after resizing by (sx, sy): u' = (u + 0.5)·sx − 0.5.
Intrinsics<double> resize_intrinsics(const Intrinsics<double>& K, double sx, double sy);
// Pixel coordinates of the resized image back to the original image.
void to_original_pixels(double sx, double sy, double* u, double* v);

}  // namespace scalehp
