// Decoding (every kind of bad file refused), the long-edge resize against
// OpenCV's float bilinear resize, and the intrinsics under resizing.
#include "image.h"

#include <dirent.h>
#include <fcntl.h>
#include <gtest/gtest.h>
#include <sys/inotify.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <cstring>
// jpeglib.h needs FILE and size_t declared before it.
#include <jpeglib.h>
#include <png.h>

#include <filesystem>
#include <iostream>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>
#include <thread>
#include <tuple>

#include "error.h"

namespace {

using scalehp::InputError;

cv::Mat random_bgr(int w, int h, int type, unsigned seed) {
  cv::Mat m(h, w, type);
  cv::RNG rng(seed);
  rng.fill(m, cv::RNG::UNIFORM, 0, CV_MAT_DEPTH(type) == CV_16U ? 65535 : 255);
  return m;
}

std::vector<uint8_t> encode(const cv::Mat& m, const std::string& ext, const std::vector<int>& params = {}) {
  std::vector<uint8_t> buf;
  cv::imencode(ext, m, buf, params);
  return buf;
}

std::string error_of(const std::vector<uint8_t>& bytes) {
  try {
    scalehp::decode_image(bytes, "img");
  } catch (const InputError& e) {
    return e.what();
  }
  return "";
}

TEST(Image, DecodesRgbGrayRgbaAnd16Bit) {
  const cv::Mat bgr = random_bgr(37, 23, CV_8UC3, 1);
  scalehp::RgbImage im = scalehp::decode_image(encode(bgr, ".png"), "a.png");
  ASSERT_EQ(im.width, 37);
  ASSERT_EQ(im.height, 23);
  const cv::Vec3b p = bgr.at<cv::Vec3b>(5, 7);
  EXPECT_EQ(im.rgb[(5 * 37 + 7) * 3 + 0], p[2]);  // stored as RGB
  EXPECT_EQ(im.rgb[(5 * 37 + 7) * 3 + 2], p[0]);

  scalehp::DecodeNotes notes;
  im = scalehp::decode_image(encode(random_bgr(9, 4, CV_8UC1, 2), ".png"), "g.png", &notes);
  EXPECT_EQ(im.rgb[3], im.rgb[4]);
  EXPECT_EQ(notes.conversions, std::vector<std::string>({"grayscale replicated to RGB"}));
  notes = {};
  im = scalehp::decode_image(encode(random_bgr(9, 4, CV_8UC4, 3), ".png"), "a.png", &notes);
  EXPECT_EQ(notes.conversions, std::vector<std::string>({"alpha channel dropped"}));
  notes = {};
  const cv::Mat deep = random_bgr(6, 5, CV_16UC3, 4);
  im = scalehp::decode_image(encode(deep, ".png"), "d.png", &notes);
  EXPECT_EQ(notes.conversions, std::vector<std::string>({"16-bit samples scaled to 8 bits"}));
  EXPECT_EQ(im.rgb[0], cv::saturate_cast<uint8_t>(deep.at<cv::Vec3w>(0, 0)[2] / 257.0));
}

// A TIFF-format EXIF block whose first directory holds `entries` (tag, type,
// count, value) after a first unrelated entry, in either byte order.
std::vector<uint8_t> exif_tiff(bool big, std::vector<std::array<uint32_t, 4>> entries) {
  std::vector<uint8_t> t;
  auto put = [&](uint32_t v, int bytes) {
    for (int k = 0; k < bytes; ++k) t.push_back(uint8_t(v >> (8 * (big ? bytes - 1 - k : k))));
  };
  t = {uint8_t(big ? 'M' : 'I'), uint8_t(big ? 'M' : 'I')};
  put(42, 2), put(8, 4);
  entries.insert(entries.begin(), {0x010f, 2, 4, 0});  // Make, not the orientation
  put(uint32_t(entries.size()), 2);
  for (const auto& e : entries) {
    put(e[0], 2), put(e[1], 2), put(e[2], 4);
    if (e[1] == 3 && e[2] == 1)
      put(e[3], 2), put(0, 2);  // a SHORT sits at the start of the field
    else
      put(e[3], 4);
  }
  put(0, 4);
  return t;
}
std::vector<uint8_t> exif_tiff(bool big, uint32_t orientation) {
  return exif_tiff(big, {{0x0112, 3, 1, orientation}});
}

// `jpeg` with an APP1 "Exif" segment holding `tiff` right after its SOI.
std::vector<uint8_t> with_app1(const std::vector<uint8_t>& jpeg, const std::vector<uint8_t>& tiff) {
  std::vector<uint8_t> seg = {
      0xff, 0xe1, uint8_t((tiff.size() + 8) >> 8), uint8_t(tiff.size() + 8), 'E', 'x', 'i', 'f', 0, 0};
  seg.insert(seg.end(), tiff.begin(), tiff.end());
  std::vector<uint8_t> out(jpeg.begin(), jpeg.begin() + 2);
  out.insert(out.end(), seg.begin(), seg.end());
  out.insert(out.end(), jpeg.begin() + 2, jpeg.end());
  return out;
}

// `png` with an eXIf chunk holding `tiff` after its IHDR.
std::vector<uint8_t> with_exif_chunk(const std::vector<uint8_t>& png, const std::vector<uint8_t>& tiff) {
  std::vector<uint8_t> c = {uint8_t(tiff.size() >> 24),
                            uint8_t(tiff.size() >> 16),
                            uint8_t(tiff.size() >> 8),
                            uint8_t(tiff.size()),
                            'e',
                            'X',
                            'I',
                            'f'};
  c.insert(c.end(), tiff.begin(), tiff.end());
  uint32_t crc = 0xffffffffu;  // over type and data
  for (size_t i = 4; i < c.size(); ++i) {
    crc ^= c[i];
    for (int k = 0; k < 8; ++k) crc = crc >> 1 ^ (0xedb88320u & (0u - (crc & 1)));
  }
  crc ^= 0xffffffffu;
  for (int k = 3; k >= 0; --k) c.push_back(uint8_t(crc >> (8 * k)));
  std::vector<uint8_t> out(png.begin(), png.begin() + 33);  // signature, IHDR
  out.insert(out.end(), c.begin(), c.end());
  out.insert(out.end(), png.begin() + 33, png.end());
  return out;
}

// What OpenCV makes of a file when it decodes to 8-bit colour, as RGB.
std::vector<uint8_t> opencv_color(const std::vector<uint8_t>& bytes, int* w, int* h) {
  cv::Mat bgr = cv::imdecode(bytes, cv::IMREAD_COLOR), rgb;
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  *w = rgb.cols, *h = rgb.rows;
  return {rgb.data, rgb.data + rgb.total() * 3};
}

// Phones store the sensor's rows and say in EXIF how to show them: the engine
// turns the pixels as OpenCV's 8-bit colour decoding (and any viewer) does,
// for all eight orientations, in JPEG and PNG, in both byte orders.
TEST(Image, AppliesTheExifOrientationAsOpenCvDoes) {
  const cv::Mat bgr = random_bgr(37, 23, CV_8UC3, 7);
  const auto jpg = encode(bgr, ".jpg"), png = encode(bgr, ".png");
  for (uint32_t o = 1; o <= 8; ++o)
    for (bool big : {false, true})
      for (const auto& bytes : {with_app1(jpg, exif_tiff(big, o)), with_exif_chunk(png, exif_tiff(big, o))}) {
        int w = 0, h = 0;
        const std::vector<uint8_t> want = opencv_color(bytes, &w, &h);
        scalehp::DecodeNotes notes;
        const scalehp::RgbImage im = scalehp::decode_image(bytes, "o.img", &notes);
        const std::string at = "orientation " + std::to_string(o) + (big ? " MM" : " II");
        ASSERT_EQ(im.width, o >= 5 ? 23 : 37) << at;
        ASSERT_EQ(im.width, w) << at;
        ASSERT_EQ(im.height, h) << at;
        EXPECT_EQ(im.rgb, want) << at;
        if (o == 1)
          EXPECT_TRUE(notes.conversions.empty()) << at;
        else {
          ASSERT_EQ(notes.conversions.size(), 1u) << at;
          EXPECT_EQ(notes.conversions[0].rfind("EXIF orientation " + std::to_string(o) + " applied", 0), 0u)
              << at;
        }
      }
}

// An orientation that is not one SHORT of 1-8, or an EXIF block cut short or
// garbled, leaves the pixels as stored; no byte of it is read out of bounds.
TEST(Image, IgnoresMalformedExif) {
  const cv::Mat bgr = random_bgr(37, 23, CV_8UC3, 8);
  const auto jpg = encode(bgr, ".jpg");
  int w = 0, h = 0;
  const std::vector<uint8_t> stored = opencv_color(jpg, &w, &h);
  std::vector<std::vector<uint8_t>> bad = {exif_tiff(false, 0),
                                           exif_tiff(false, 9),
                                           exif_tiff(true, 65535),
                                           exif_tiff(false, {{0x0112, 4, 1, 6}}),  // a LONG
                                           exif_tiff(false, {{0x0112, 3, 2, 6}}),  // two SHORTs
                                           {'I', 'I', 42, 0, 0xff, 0xff, 0xff, 0x7f},
                                           {'I', 'I'},
                                           {}};
  const auto good = exif_tiff(true, 6);
  std::mt19937 rng(9);
  for (int i = 0; i < 200; ++i) {  // garbled and cut short
    std::vector<uint8_t> t = good;
    for (int k = 0; k < 3; ++k) t[rng() % t.size()] = uint8_t(rng());
    t.resize(rng() % (t.size() + 1));
    bad.push_back(t);
  }
  for (size_t i = 0; i < bad.size(); ++i) {
    const scalehp::RgbImage im = scalehp::decode_image(with_app1(jpg, bad[i]), "bad.jpg");
    if (i < 8)
      EXPECT_EQ(im.rgb, stored) << "case " << i;
    else
      EXPECT_EQ(size_t(im.width) * size_t(im.height), size_t(37 * 23)) << "case " << i;
  }
}

// 16 bits to 8 round v / 257, exactly; floats round 255·v, clamped, NaN to 0.
TEST(Image, DeepSamplesAreScaledByTheStatedRule) {
  cv::Mat deep(256, 256, CV_16UC1);
  for (int v = 0; v < 65536; ++v) deep.at<uint16_t>(v / 256, v % 256) = uint16_t(v);
  scalehp::RgbImage im = scalehp::decode_image(encode(deep, ".png"), "d.png");
  for (int v = 0; v < 65536; ++v) {
    ASSERT_EQ(im.rgb[size_t(v) * 3], uint8_t((v + 128) / 257)) << v;
    ASSERT_EQ(im.rgb[size_t(v) * 3], uint8_t(std::lround(v / 257.0))) << v;
  }
  const std::vector<float> values = {NAN,        INFINITY, -INFINITY, -1.f, 0.f,      0.3f / 255,
                                     0.7f / 255, 0.5f,     1.f,       2.f,  0.123456f};
  cv::Mat f(1, int(values.size()), CV_32FC1, const_cast<float*>(values.data()));
  scalehp::DecodeNotes notes;
  im = scalehp::decode_image(encode(f, ".tiff"), "f.tiff", &notes);
  EXPECT_EQ(notes.conversions,
            std::vector<std::string>({"floating-point samples scaled to 8 bits; 1 NaN sample read as 0",
                                      "grayscale replicated to RGB"}));
  const std::vector<int> want = {0, 255, 0, 0, 0, 0, 1, 128, 255, 255, 31};
  for (size_t i = 0; i < values.size(); ++i) EXPECT_EQ(int(im.rgb[i * 3]), want[i]) << values[i];
  // The count is of samples, not pixels (PFM: a 3-channel TIFF from OpenCV is LogLuv).
  cv::Mat g(3, 2, CV_32FC3, cv::Scalar(0.25f, NAN, 0.5f));
  notes = {};
  scalehp::decode_image(encode(g, ".pfm"), "g.pfm", &notes);
  EXPECT_EQ(notes.conversions,
            std::vector<std::string>({"floating-point samples scaled to 8 bits; 6 NaN samples read as 0"}));
  notes = {};
  scalehp::decode_image(encode(cv::Mat(2, 2, CV_32FC3, cv::Scalar(0.25f, 0.5f, 1.f)), ".pfm"), "h.pfm",
                        &notes);
  EXPECT_EQ(notes.conversions, std::vector<std::string>({"floating-point samples scaled to 8 bits"}));
}

TEST(Image, RefusesEmptyCorruptTruncatedAndMissing) {
  EXPECT_EQ(error_of({}), "img: the image file is empty");
  EXPECT_NE(error_of({'n', 'o', 't', ' ', 'a', 'n', ' ', 'i', 'm', 'a', 'g', 'e'}).find("not an image"), std::string::npos);
  const auto jpg = encode(random_bgr(64, 48, CV_8UC3, 5), ".jpg");
  EXPECT_EQ(error_of(jpg), "");
  EXPECT_EQ(error_of(std::vector<uint8_t>(jpg.begin(), jpg.begin() + jpg.size() / 2)),
            "img: truncated JPEG (no end-of-image marker)");
  const auto png = encode(random_bgr(64, 48, CV_8UC3, 6), ".png");
  EXPECT_NE(error_of(std::vector<uint8_t>(png.begin(), png.begin() + png.size() / 2)), "");
  EXPECT_THROW(scalehp::load_image("/nonexistent.jpg"), InputError);
  const std::string dir = ::testing::TempDir();
  try {
    scalehp::load_image(dir);
    ADD_FAILURE() << "a directory was decoded";
  } catch (const InputError& e) {
    EXPECT_EQ(std::string(e.what()), dir + ": is a directory, not an image file");
  }
}

// The size read from the header equals the decoded size, for every format
// peek_image_size reads, at sizes of one pixel, odd sizes and a long strip.
TEST(Image, PeekedSizesAreTheDecodedSizes) {
  struct Format {
    const char* ext;
    int type;
    std::vector<int> params;
  };
  const std::vector<Format> formats = {
      {".png", CV_8UC3, {}},
      {".png", CV_16UC1, {}},
      {".jpg", CV_8UC3, {}},
      {".jpg", CV_8UC1, {cv::IMWRITE_JPEG_PROGRESSIVE, 1}},
      {".bmp", CV_8UC3, {}},
      {".bmp", CV_8UC4, {}},
      {".webp", CV_8UC3, {cv::IMWRITE_WEBP_QUALITY, 90}},   // lossy: a VP8 chunk
      {".webp", CV_8UC3, {cv::IMWRITE_WEBP_QUALITY, 101}},  // lossless: VP8L
      {".webp", CV_8UC4, {cv::IMWRITE_WEBP_QUALITY, 90}},   // lossy with alpha: VP8X
      {".tiff", CV_8UC3, {}},
      {".tiff", CV_16UC1, {}},
      {".pbm", CV_8UC1, {}},
      {".pgm", CV_8UC1, {}},
      {".ppm", CV_8UC3, {}},
      {".pfm", CV_32FC3, {}},
      {".ras", CV_8UC3, {}},
      {".hdr", CV_32FC3, {}},
      {".exr", CV_32FC3, {}},
      {".jp2", CV_8UC3, {}},
  };
  const std::vector<std::pair<int, int>> sizes = {{1, 1},   {37, 23}, {23, 37}, {1001, 3},
                                                  {2, 700}, {50, 40}, {33, 701}};
  for (const Format& f : formats)
    for (const auto& [w, h] : sizes) {
      if (f.ext == std::string(".jp2") && std::min(w, h) < 32) continue;  // OpenCV's encoder needs 32
      const std::vector<uint8_t> file = encode(random_bgr(w, h, f.type, unsigned(w * h)), f.ext, f.params);
      const cv::Mat decoded = cv::imdecode(file, cv::IMREAD_UNCHANGED);
      ASSERT_EQ(decoded.cols * decoded.rows, w * h) << f.ext;
      EXPECT_EQ(error_of(file), "") << f.ext << " " << w << "x" << h;  // a whole file is not "truncated"
      int64_t pw = -1, ph = -1;
      ASSERT_TRUE(scalehp::peek_image_size(file, &pw, &ph)) << f.ext << " " << w << "x" << h;
      EXPECT_EQ(pw, decoded.cols) << f.ext;
      EXPECT_EQ(ph, decoded.rows) << f.ext;
      // A file cut short within its header gives no size, or the right one.
      for (size_t cut = 0; cut < std::min(file.size(), size_t(400)); ++cut) {
        pw = ph = -1;
        if (scalehp::peek_image_size(std::vector<uint8_t>(file.begin(), file.begin() + long(cut)), &pw,
                                     &ph) &&
            (pw != w || ph != h))
          ADD_FAILURE() << f.ext << " cut to " << cut << " bytes gave " << pw << "x" << ph;
      }
    }
  // A top-down BMP stores its height negated.
  std::vector<uint8_t> bmp = encode(random_bgr(37, 23, CV_8UC3, 9), ".bmp");
  const int32_t negated = -23;
  std::memcpy(&bmp[22], &negated, 4);
  int64_t pw = 0, ph = 0;
  ASSERT_TRUE(scalehp::peek_image_size(bmp, &pw, &ph));
  EXPECT_EQ(pw, 37);
  EXPECT_EQ(ph, 23);
  const cv::Mat top_down = cv::imdecode(bmp, cv::IMREAD_UNCHANGED);
  EXPECT_EQ(top_down.rows, 23);
  // A bare JPEG 2000 codestream: a JP2 file's, out of its box.
  const std::vector<uint8_t> jp2 = encode(random_bgr(50, 40, CV_8UC3, 9), ".jp2");
  const uint8_t soc[4] = {0xff, 0x4f, 0xff, 0x51};
  const std::vector<uint8_t> j2k(std::search(jp2.begin(), jp2.end(), soc, soc + 4), jp2.end());
  ASSERT_EQ(cv::imdecode(j2k, cv::IMREAD_UNCHANGED).cols, 50);
  ASSERT_TRUE(scalehp::peek_image_size(j2k, &pw, &ph));
  EXPECT_EQ(pw, 50);
  EXPECT_EQ(ph, 40);
  // Files it does not read.
  EXPECT_FALSE(scalehp::peek_image_size({'G', 'I', 'F', '8', '9', 'a', 1, 0, 1, 0, 0, 0}, &pw, &ph));
  EXPECT_FALSE(
      scalehp::peek_image_size({'n', 'o', 't', ' ', 'a', 'n', ' ', 'i', 'm', 'a', 'g', 'e'}, &pw, &ph));
}

// A header that claims more than kMaxImagePixels, or a side longer than
// kMaxImageSide, is refused with the size it claims before anything is decoded,
// in each format read.
TEST(Image, HugeImagesAreRefusedByTheirHeaderInEveryFormat) {
  const std::string too_many = " pixels is more than the 100000000 the engine accepts (downscale it first)";
  std::vector<uint8_t> png = encode(random_bgr(37, 23, CV_8UC3, 1), ".png");
  png[16] = 0, png[17] = 0, png[18] = 0x30, png[19] = 0x39;  // 12345 wide
  png[20] = 0, png[21] = 0, png[22] = 0x1f, png[23] = 0xa5;  // 8101 high
  EXPECT_EQ(error_of(png), "img: 12345x8101" + too_many);
  for (int i = 16; i < 24; ++i) png[size_t(i)] = 0xff;  // whose product overflows 64 bits
  EXPECT_EQ(error_of(png), "img: 4294967295x4294967295" + too_many);
  std::vector<uint8_t> bmp = encode(random_bgr(37, 23, CV_8UC3, 2), ".bmp");
  const int32_t size[2] = {12345, -8101};
  std::memcpy(&bmp[18], size, 8);
  EXPECT_EQ(error_of(bmp), "img: 12345x8101" + too_many);
  std::vector<uint8_t> webp = encode(random_bgr(37, 23, CV_8UC3, 3), ".webp", {cv::IMWRITE_WEBP_QUALITY, 90});
  webp[26] = 12345 & 0xff, webp[27] = 12345 >> 8, webp[28] = 8101 & 0xff, webp[29] = 8101 >> 8;
  EXPECT_EQ(error_of(webp), "img: 12345x8101" + too_many);
  const std::string pnm = "P6\n# a comment\n12345 8101\n255\n";
  EXPECT_EQ(error_of(std::vector<uint8_t>(pnm.begin(), pnm.end())), "img: 12345x8101" + too_many);
  const std::string hdr = "#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 40000 +X 50000\n";
  EXPECT_EQ(error_of(std::vector<uint8_t>(hdr.begin(), hdr.end())), "img: 50000x40000" + too_many);
  // A side past OpenCV's limit on one, within the limit on pixels.
  const std::string side = " pixels has a side longer than the 1048576 the engine accepts";
  png[16] = 0, png[17] = 0x1e, png[18] = 0x84, png[19] = 0x80;  // 2000000 wide
  png[20] = 0, png[21] = 0, png[22] = 0, png[23] = 3;           // 3 high
  EXPECT_EQ(error_of(png), "img: 2000000x3" + side);
  const std::string wide = "#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 1 +X 2000000\n";
  EXPECT_EQ(error_of(std::vector<uint8_t>(wide.begin(), wide.end())), "img: 2000000x1" + side);
  // JPEG 2000 (its codestream's size, and the JP2 header's) and OpenEXR (its data window).
  std::vector<uint8_t> jp2 = encode(random_bgr(50, 40, CV_8UC3, 4), ".jp2");  // 32 px at least
  const uint8_t siz[2] = {0xff, 0x51};
  const size_t at = size_t(std::search(jp2.begin(), jp2.end(), siz, siz + 2) - jp2.begin());
  ASSERT_LT(at + 30, jp2.size());
  const uint8_t big[8] = {0, 0, 0xc3, 0x50, 0, 0, 0x9c, 0x40};  // 50000, 40000
  for (size_t i : {at + 6, at + 22})
    std::copy(big, big + 8, jp2.begin() + long(i));  // the image's size, its tile's
  const uint8_t ihdr[4] = {'i', 'h', 'd', 'r'};      // and the JP2 header's, height first
  const auto header = std::search(jp2.begin(), jp2.end(), ihdr, ihdr + 4) + 4;
  ASSERT_LT(header + 8, jp2.end());
  std::copy(big + 4, big + 8, header), std::copy(big, big + 4, header + 4);
  EXPECT_EQ(error_of(jp2), "img: 50000x40000" + too_many);
  std::vector<uint8_t> exr = encode(random_bgr(50, 40, CV_32FC3, 5), ".exr");
  static const char kWindow[] = "dataWindow\0box2i\0";
  const auto window = std::search(exr.begin(), exr.end(), kWindow, kWindow + sizeof kWindow - 1);
  ASSERT_NE(window, exr.end());
  const int32_t box[4] = {-5, 7, 29994, 30006};  // 30000 x 30000, not at the origin
  std::memcpy(&*(window + sizeof kWindow - 1 + 4), box, sizeof box);
  EXPECT_EQ(error_of(exr), "img: 30000x30000" + too_many);
}

// A header that declares no pixels is refused by name, in every format whose
// size peek_image_size reads (OpenCV would say only that it cannot decode it,
// or, for a PFM, fail an assertion).
TEST(Image, HeadersDeclaringNoPixelsAreRefusedByName) {
  const std::string none = " image, which has no pixels";
  std::vector<uint8_t> png = encode(random_bgr(37, 23, CV_8UC3, 1), ".png");
  png[16] = png[17] = png[18] = png[19] = 0;
  EXPECT_EQ(error_of(png), "img: its header declares a 0x23" + none);
  std::vector<uint8_t> bmp = encode(random_bgr(37, 23, CV_8UC3, 2), ".bmp");
  bmp[22] = bmp[23] = bmp[24] = bmp[25] = 0;
  EXPECT_EQ(error_of(bmp), "img: its header declares a 37x0" + none);
  std::vector<uint8_t> ras = encode(random_bgr(37, 23, CV_8UC3, 3), ".ras");
  ras[4] = ras[5] = ras[6] = ras[7] = 0;
  EXPECT_EQ(error_of(ras), "img: its header declares a 0x23" + none);
  for (const std::string& head : {std::string("P6\n0 5\n255\n"), std::string("PF\n5 0\n-1\n"),
                                  std::string("#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 0 +X 5\n")}) {
    std::vector<uint8_t> file(head.begin(), head.end());
    file.resize(head.size() + 300, 0x40);
    const bool wide = head[0] == 'P' && head[1] == '6';
    EXPECT_EQ(error_of(file), std::string("img: its header declares a ") + (wide ? "0x5" : "5x0") + none)
        << head;
  }
}

// Formats that OpenCV decodes only from a file go through a copy in $TMPDIR,
// removed however the decoding ends. cv::imdecode made a file of its own there
// (in $OPENCV_TEMP_PATH, or /tmp), and left it behind when the header failed
// its size checks: one file per bad image, for as long as a service runs.
TEST(Image, DecodingLeavesNoTemporaryFilesBehind) {
  char dir_template[] = "/tmp/scalehp-image-test-XXXXXX";
  ASSERT_NE(mkdtemp(dir_template), nullptr);
  const std::string dir = dir_template;
  struct Removed {  // however the test ends
    std::string dir;
    ~Removed() { std::filesystem::remove_all(dir); }
  } removed{dir};
  struct Env {  // TMPDIR and OPENCV_TEMP_PATH set for the test, restored after
    std::string name, old;
    bool had;
    Env(const char* n, const std::string& v) : name(n), had(std::getenv(n) != nullptr) {
      if (had) old = std::getenv(n);
      setenv(n, v.c_str(), 1);
    }
    ~Env() { had ? setenv(name.c_str(), old.c_str(), 1) : unsetenv(name.c_str()); }
  };
  auto files_in = [&] {
    std::vector<std::string> names;
    if (DIR* d = opendir(dir.c_str())) {
      while (const dirent* e = readdir(d))
        if (e->d_name[0] != '.') names.push_back(e->d_name);
      closedir(d);
    }
    return names;
  };
  const cv::Mat floats = [] {
    cv::Mat m(40, 50, CV_32FC3);
    cv::RNG(5).fill(m, cv::RNG::UNIFORM, 0.0, 1.0);
    return m;
  }();
  const std::vector<uint8_t> good[] = {encode(floats, ".pfm"), encode(floats, ".hdr"), encode(floats, ".exr"),
                                       encode(random_bgr(50, 40, CV_8UC3, 6), ".ras")};
  // A PFM 0 pixels wide, in 12 digits: more than peek_image_size reads, so that OpenCV's
  // own size check (outside its error handling) refuses it.
  std::string zero_wide = "PF\n000000000000 40\n-1\n";
  zero_wide.resize(zero_wide.size() + 50 * 40 * 12, '\0');
  const std::vector<uint8_t> pfm(zero_wide.begin(), zero_wide.end());
  // Where the file system makes files with no name, the copy never has one, so a
  // process killed while OpenCV decodes leaves nothing either: no file is ever
  // created in the directory.
  const bool unnamed = [&] {
    const int fd = ::open(dir.c_str(), O_TMPFILE | O_RDWR | O_CLOEXEC, 0600);
    return fd >= 0 && ::close(fd) == 0;
  }();
  const int watch = inotify_init1(IN_NONBLOCK | IN_CLOEXEC);
  ASSERT_GE(watch, 0);
  ASSERT_GE(inotify_add_watch(watch, dir.c_str(), IN_CREATE | IN_MOVED_TO), 0);
  auto created = [&] {  // the names created since the last call
    std::vector<std::string> names;
    alignas(inotify_event) char buffer[4096];
    for (ssize_t n; (n = ::read(watch, buffer, sizeof buffer)) > 0;)
      for (char* p = buffer; p < buffer + n;
           p += sizeof(inotify_event) + reinterpret_cast<inotify_event*>(p)->len)
        names.push_back(reinterpret_cast<inotify_event*>(p)->name);
    return names;
  };
  {
    const Env tmpdir("TMPDIR", dir), opencv("OPENCV_TEMP_PATH", dir);
    for (const auto& file : good) {
      EXPECT_EQ(scalehp::decode_image(file, "img").width, 50);
      EXPECT_EQ(files_in(), std::vector<std::string>());
      if (unnamed) {
        EXPECT_EQ(created(), std::vector<std::string>()) << "a named copy";
      }
    }
    EXPECT_EQ(error_of(pfm), "img: cannot decode the image (OpenCV: size.width > 0)");
    EXPECT_EQ(files_in(), std::vector<std::string>()) << "the PFM 0 pixels wide";
    for (const auto& file : good) {
      EXPECT_NE(error_of(std::vector<uint8_t>(file.begin(), file.begin() + long(file.size() / 2))), "");
      EXPECT_EQ(files_in(), std::vector<std::string>()) << "a file cut short";
    }
  }
  // Where no copy can be written, the error says where, and what to do; formats
  // decoded from memory do not need one.
  const Env tmpdir("TMPDIR", dir + "/missing");
  try {
    scalehp::decode_image(good[0], "img");
    ADD_FAILURE() << "decoded a PFM without a temporary copy";
  } catch (const InputError& e) {
    ADD_FAILURE() << "not bad input: " << e.what();
  } catch (const scalehp::Error& e) {
    EXPECT_EQ(std::string(e.what()),
              "img: cannot write the temporary copy that OpenCV decodes this format from, in " + dir +
                  "/missing (set TMPDIR to a writable directory): No such file or directory");
  }
  for (const char* ext : {".png", ".jpg", ".bmp", ".tiff", ".webp", ".ppm", ".jp2"})
    EXPECT_EQ(scalehp::decode_image(encode(random_bgr(50, 40, CV_8UC3, 7), ext), "img").width, 50) << ext;
  EXPECT_EQ(files_in(), std::vector<std::string>());
  ::close(watch);
}

// A PNG, BMP, binary PNM or PFM cut short is refused as truncated, before
// OpenCV's decoders print their own complaint; bytes appended after a PNG's IEND
// chunk are not a cut.
TEST(Image, TruncatedPngBmpAndPnmAreRefusedByName) {
  const std::vector<uint8_t> png = encode(random_bgr(61, 47, CV_8UC3, 7), ".png");
  for (size_t keep : {size_t(40), png.size() / 2, png.size() - 1})
    EXPECT_EQ(error_of(std::vector<uint8_t>(png.begin(), png.begin() + long(keep))),
              "img: truncated PNG (no IEND chunk)")
        << keep;
  std::vector<uint8_t> appended = png;
  appended.resize(png.size() + 10000, 0x5a);
  EXPECT_EQ(error_of(appended), "");
  for (int type : {CV_8UC3, CV_8UC4, CV_8UC1}) {
    const std::vector<uint8_t> bmp = encode(random_bgr(61, 47, type, 8), ".bmp");  // rows padded to 4 bytes
    EXPECT_EQ(error_of(bmp), "");
    const size_t keep = bmp.size() - 3;
    EXPECT_EQ(error_of(std::vector<uint8_t>(bmp.begin(), bmp.begin() + long(keep))),
              "img: truncated BMP (its rows end at byte " + std::to_string(bmp.size()) + ", the file at " +
                  std::to_string(keep) + ")");
  }
  for (const auto& [ext, type, name] : {std::tuple{".pbm", CV_8UC1, "PNM"},
                                        {".pgm", CV_8UC1, "PNM"},
                                        {".pgm", CV_16UC1, "PNM"},
                                        {".ppm", CV_8UC3, "PNM"},
                                        {".pfm", CV_32FC3, "PFM"},
                                        {".pfm", CV_32FC1, "PFM"}}) {
    const std::vector<uint8_t> pnm = encode(random_bgr(61, 47, type, 9), ext);
    EXPECT_EQ(error_of(pnm), "") << ext;
    const size_t keep = pnm.size() - 3;
    EXPECT_EQ(error_of(std::vector<uint8_t>(pnm.begin(), pnm.begin() + long(keep))),
              std::string("img: truncated ") + name + " (its rows end at byte " + std::to_string(pnm.size()) +
                  ", the file at " + std::to_string(keep) + ")")
        << ext << " " << type;
  }
}

// Formats OpenCV does not read (a phone's HEIC, a GIF from the web) are named,
// with what to do, rather than called corrupt.
TEST(Image, NamesTheFormatsOpenCvCannotDecode) {
  auto file = [](const std::string& head) {
    std::vector<uint8_t> b(head.begin(), head.end());
    b.resize(64, 0x5a);
    return b;
  };
  const std::string tail = ", which OpenCV cannot decode (convert it to JPEG or PNG)";
  EXPECT_EQ(error_of(file("GIF89a")), "img: a GIF image" + tail);
  EXPECT_EQ(error_of(file(std::string("\0\0\0\x18", 4) + "ftypheic")), "img: a HEIF/HEIC image" + tail);
  EXPECT_EQ(error_of(file(std::string("\0\0\0\x18", 4) + "ftypmif1")), "img: a HEIF/HEIC image" + tail);
  EXPECT_EQ(error_of(file(std::string("\0\0\0\x1c", 4) + "ftypavif")), "img: an AVIF image" + tail);
  EXPECT_EQ(error_of(file(std::string("\0\0\0\x0cJXL \r\n", 10))), "img: a JPEG XL image" + tail);
  EXPECT_EQ(error_of(file("\xff\x0a")), "img: a JPEG XL image" + tail);  // a bare codestream
  EXPECT_EQ(error_of(file("8BPS")), "img: a Photoshop document" + tail);
  EXPECT_EQ(error_of(file("\x0a\x0b\x0c\x0d")),
            "img: not an image OpenCV can decode, or a corrupt/truncated one");
}

TEST(Image, VideosAreNamedByTheirContainerNotDecoded) {
  // Each container's signature, padded with bytes of no format; HEIF, AVIF and
  // a Canon raw share MP4's ftyp box but are images, and a GIF starts as a
  // transport stream does ("G").
  const auto file = [](const std::string& head, char fill = 'Z') {
    std::vector<uint8_t> b(head.begin(), head.end());
    b.resize(400, uint8_t(fill));
    return b;
  };
  std::vector<uint8_t> ts = file("G", 'Z'), m2ts = file("\x01\x02\x03\x04G");
  ts[188] = ts[376] = 'G';
  m2ts[196] = m2ts[388] = 'G';
  const std::vector<std::pair<std::vector<uint8_t>, std::string>> videos = {
      {file(std::string("\0\0\0\x18", 4) + "ftypisom"), "an MP4/QuickTime video"},
      {file(std::string("\0\0\0\x14", 4) + "ftypqt  "), "an MP4/QuickTime video"},
      {file(std::string("\0\0\0\x14", 4) + "ftyp3gp4"), "an MP4/QuickTime video"},
      {file(std::string("\0\0\0\x08", 4) + "wide"), "an MP4/QuickTime video"},
      {file(std::string("RIFF\x10\0\0\0AVI LIST", 16)), "an AVI video"},
      {file("\x1a\x45\xdf\xa3"), "a Matroska/WebM video"},
      {ts, "an MPEG transport stream (a video)"},
      {m2ts, "an MPEG transport stream (a video)"},
      {file(std::string("\0\0\x01\xba", 4)), "an MPEG program stream (a video)"},
      {file(std::string("\0\0\x01\xb3", 4)), "an MPEG video stream"},
      {file("FLV\x01"), "a Flash video"},
      {file("\x30\x26\xb2\x75\x8e\x66\xcf\x11"), "an ASF/WMV video"},
      {file("OggS"), "an Ogg file (a video or audio)"}};
  for (const auto& [bytes, name] : videos) {
    ASSERT_NE(scalehp::video_format(bytes), nullptr) << name;
    EXPECT_EQ(scalehp::video_format(bytes), name);
    EXPECT_EQ(error_of(bytes), "img: " + name +
                                   ", not an image (`scalehp infer` reads a video from its file, named with "
                                   "a video's extension or none)");
  }
  std::vector<uint8_t> gif = file("GIF89a");
  gif[188] = gif[376] = 'G';
  for (const std::vector<uint8_t>& image :
       {file(std::string("\0\0\0\x18", 4) + "ftypheic"), file(std::string("\0\0\0\x1c", 4) + "ftypavif"),
        file(std::string("\0\0\0\x18", 4) + "ftypcrx "), gif, file(std::string("RIFF\x10\0\0\0WEBPVP8 ", 16)),
        encode(random_bgr(37, 23, CV_8UC3, 1), ".png"), encode(random_bgr(37, 23, CV_8UC3, 1), ".jpg")})
    EXPECT_EQ(scalehp::video_format(image), nullptr);
  EXPECT_EQ(scalehp::video_format({}), nullptr);
}

TEST(Image, DamagedFilesOfOpenCvsOwnDecodersAreRefusedWithItsReason) {
  // OpenCV's imread catches what its decoders throw and prints it to std::cerr,
  // naming the engine's temporary copy ("imread_('/proc/self/fd/3'): can't read
  // header: unknown exception"), and OpenJPEG's errors go to its log there too:
  // a stray line, then an error that did not say why. The reason is now the
  // error's, and nothing reaches stderr. tools/scalehp/tests' twin checks the
  // reference's words.
  cv::Mat floats(40, 50, CV_32FC3);
  cv::RNG(5).fill(floats, cv::RNG::UNIFORM, 0.0, 1.0);
  const std::vector<uint8_t> exr = encode(floats, ".exr"), hdr = encode(floats, ".hdr");
  const std::vector<uint8_t> jp2 = encode(random_bgr(50, 40, CV_8UC3, 7), ".jp2");
  const std::string opencv = "img: not an image OpenCV can decode, or a corrupt/truncated one (OpenCV: ";
  const auto cut = [](const std::vector<uint8_t>& b, size_t n) {
    return std::vector<uint8_t>(b.begin(), b.begin() + n);
  };
  testing::internal::CaptureStderr();
  EXPECT_EQ(error_of(cut(exr, 300)), opencv + "can't read header)");
  EXPECT_EQ(error_of(cut(hdr, hdr.size() / 2)), opencv + "can't read data: RGBE read error)");
  EXPECT_EQ(error_of(cut(jp2, 20)),
            opencv + "OpenJPEG2000: Invalid box size 20 for box 'ftyp'. Need 12 bytes, 0 bytes remaining)");
  EXPECT_EQ(scalehp::decode_image(exr, "img").width, 50);  // the whole files decode
  EXPECT_EQ(scalehp::decode_image(hdr, "img").width, 50);
  EXPECT_EQ(scalehp::decode_image(jp2, "img").width, 50);
  EXPECT_EQ(testing::internal::GetCapturedStderr(), "");
}

// The capture of OpenCV's lines swapped std::cerr's buffer for the decode's while it
// ran: another thread's writes to std::cerr then were lost, or became an image's reason
// ("(OpenCV: APP LINE 54994)"). Only the decoding thread's text is held now.
TEST(Image, OpenCvsLinesAreHeldWithoutTakingOtherThreadsStderr) {
  cv::Mat floats(40, 50, CV_32FC3);
  cv::RNG(5).fill(floats, cv::RNG::UNIFORM, 0.0, 1.0);
  const std::vector<uint8_t> exr = encode(floats, ".exr");
  const std::vector<uint8_t> cut(exr.begin(), exr.begin() + 300);
  const std::string want =
      "img: not an image OpenCV can decode, or a corrupt/truncated one (OpenCV: can't read header)";
  testing::internal::CaptureStderr();
  std::atomic<bool> done{false};
  std::atomic<int> written{0};
  std::thread app([&] {
    for (int n = 0; !done || n < 2000; ++n) {
      std::cerr << "APP LINE " << n << "\n";
      written = n + 1;
    }
  });
  while (written < 100) std::this_thread::yield();  // the decodes run while it writes
  std::vector<std::string> errors;
  for (int i = 0; i < 200; ++i) errors.push_back(error_of(cut));
  done = true;
  app.join();
  const std::string printed = testing::internal::GetCapturedStderr();
  for (const std::string& e : errors) EXPECT_EQ(e, want);
  size_t lines = 0;
  for (size_t at = printed.find("APP LINE "); at != std::string::npos; at = printed.find("APP LINE ", at + 1))
    ++lines;
  EXPECT_EQ(lines, size_t(written.load()));
  EXPECT_EQ(printed.find("imread"), std::string::npos);
  EXPECT_EQ(printed.find("can't read"), std::string::npos);
}

TEST(Image, ResizeMatchesTheReferencesOpenCvResize) {
  // The Python reference resizes the 8-bit RGB image with cv2.resize(INTER_LINEAR)
  // and normalizes in float32; the engine must produce the same input exactly.
  for (auto [w, h, L] : std::vector<std::array<int, 3>>{{37, 23, 16}, {23, 37, 50}, {640, 480, 256}, {1, 1, 7}, {300, 7, 64}}) {
    const cv::Mat bgr = random_bgr(w, h, CV_8UC3, 7);
    scalehp::RgbImage im = scalehp::decode_image(encode(bgr, ".png"), "x.png");
    scalehp::NetworkInput in = scalehp::preprocess(im, L);
    ASSERT_EQ(std::max(in.width, in.height), L);
    cv::Mat rgb, ref;
    cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
    cv::resize(rgb, ref, cv::Size(in.width, in.height), 0, 0, cv::INTER_LINEAR);
    const float mean[3] = {0.485f, 0.456f, 0.406f}, stdv[3] = {0.229f, 0.224f, 0.225f};
    double worst = 0;
    for (int y = 0; y < in.height; ++y)
      for (int x = 0; x < in.width; ++x)
        for (int c = 0; c < 3; ++c) {
          const float want = (float(ref.at<cv::Vec3b>(y, x)[c]) / 255.0f - mean[c]) / stdv[c];
          worst = std::max(worst, double(std::abs(in.chw[(c * in.height + y) * in.width + x] - want)));
        }
    EXPECT_EQ(worst, 0.0) << w << "x" << h << " -> long edge " << L;
  }
}

TEST(Image, IntrinsicsFollowThePixelCentreConvention) {
  const scalehp::Intrinsics<double> K{500, 480, 320.5, 241};
  const double sx = 256.0 / 640, sy = 192.0 / 480;
  const scalehp::Intrinsics<double> k = scalehp::resize_intrinsics(K, sx, sy);
  // A 3D point projects to the same place before and after resizing.
  const double X = 0.03, Y = -0.02, Z = 0.4;
  double u = K.fx * X / Z + K.cx, v = K.fy * Y / Z + K.cy;
  double ur = k.fx * X / Z + k.cx, vr = k.fy * Y / Z + k.cy;
  scalehp::to_original_pixels(sx, sy, &ur, &vr);
  EXPECT_NEAR(ur, u, 1e-9);
  EXPECT_NEAR(vr, v, 1e-9);

  scalehp::check_intrinsics(K, 640, 480, "K");
  EXPECT_THROW(scalehp::check_intrinsics({0, 480, 320, 240}, 640, 480, "K"), InputError);
  EXPECT_THROW(scalehp::check_intrinsics({500, -1, 320, 240}, 640, 480, "K"), InputError);
  EXPECT_THROW(scalehp::check_intrinsics({500, 480, std::nan(""), 240}, 640, 480, "K"), InputError);
  EXPECT_THROW(scalehp::check_intrinsics({500, 480, 1e6, 240}, 640, 480, "K"), InputError);
  // Focal lengths within [0.05, 100] long edges, pixel aspect within [1/4, 4].
  scalehp::check_intrinsics({32, 32, 320, 240}, 640, 480, "K");
  scalehp::check_intrinsics({64000, 64000, 320, 240}, 640, 480, "K");
  scalehp::check_intrinsics({400, 100, 320, 240}, 640, 480, "K");
  for (const scalehp::Intrinsics<double> bad :
       {scalehp::Intrinsics<double>{31.9, 500, 320, 240}, scalehp::Intrinsics<double>{500, 31.9, 320, 240},
        scalehp::Intrinsics<double>{64001, 64000, 320, 240}, scalehp::Intrinsics<double>{1e30, 1e30, 320, 240},
        scalehp::Intrinsics<double>{401, 100, 320, 240}, scalehp::Intrinsics<double>{100, 401, 320, 240}}) {
    try {
      scalehp::check_intrinsics(bad, 640, 480, "K");
      ADD_FAILURE() << "accepted fx " << bad.fx << ", fy " << bad.fy;
    } catch (const InputError& e) {
      const std::string what = e.what();
      EXPECT_EQ(what.rfind("K: ", 0), 0u) << what;
      EXPECT_TRUE(what.find("focal length") != std::string::npos || what.find("pixel aspect") != std::string::npos)
          << what;
    }
  }
}

// A JPEG written with libjpeg itself, for the kinds cv::imencode does not write:
// `in` samples of `components` channels in `space`, stored as `stored`, the
// first component sampled `luma_h` x `luma_v` times as densely as the others.
std::vector<uint8_t> libjpeg_encode(const std::vector<uint8_t>& in, int w, int h, int components,
                                    J_COLOR_SPACE space, J_COLOR_SPACE stored, bool arithmetic,
                                    int restart_rows, int luma_h = 2, int luma_v = 2) {
  jpeg_compress_struct info{};
  jpeg_error_mgr errors{};
  info.err = jpeg_std_error(&errors);
  jpeg_create_compress(&info);
  unsigned char* out = nullptr;
  unsigned long size = 0;
  jpeg_mem_dest(&info, &out, &size);
  info.image_width = JDIMENSION(w);
  info.image_height = JDIMENSION(h);
  info.input_components = components;
  info.in_color_space = space;
  jpeg_set_defaults(&info);
  jpeg_set_colorspace(&info, stored);
  jpeg_set_quality(&info, 80, TRUE);
  info.arith_code = arithmetic ? TRUE : FALSE;
  info.restart_in_rows = restart_rows;
  if (stored == JCS_YCbCr || stored == JCS_YCCK) {
    info.comp_info[0].h_samp_factor = luma_h;
    info.comp_info[0].v_samp_factor = luma_v;
  }
  jpeg_start_compress(&info, TRUE);
  while (info.next_scanline < info.image_height) {
    JSAMPROW row = const_cast<uint8_t*>(in.data()) + size_t(info.next_scanline) * size_t(w * components);
    jpeg_write_scanlines(&info, &row, 1);
  }
  jpeg_finish_compress(&info);
  jpeg_destroy_compress(&info);
  std::vector<uint8_t> bytes(out, out + size);
  free(out);
  return bytes;
}

// What cv::imdecode(IMREAD_UNCHANGED) makes of `bytes`, as RGB: the engine's JPEG
// decoding is meant to match it to the bit. Empty where OpenCV decodes nothing;
// `printed` receives what OpenCV's libjpeg printed.
std::vector<uint8_t> opencv_rgb(const std::vector<uint8_t>& bytes, std::string* printed = nullptr) {
  testing::internal::CaptureStderr();
  const cv::Mat img = cv::imdecode(bytes, cv::IMREAD_UNCHANGED);
  const std::string err = testing::internal::GetCapturedStderr();
  if (printed) *printed = err;
  if (img.empty()) return {};
  cv::Mat rgb;
  cv::cvtColor(img, rgb, img.channels() == 1 ? cv::COLOR_GRAY2RGB : cv::COLOR_BGR2RGB);
  return std::vector<uint8_t>(rgb.data, rgb.data + rgb.total() * 3);
}

// The engine decodes JPEG with libjpeg itself, and gets OpenCV's pixels to the
// bit: every kind of JPEG, at awkward sizes.
TEST(Image, JpegDecodesAsOpenCvDecodesIt) {
  int checked = 0;
  for (const cv::Size size : {cv::Size(1, 1), cv::Size(17, 9), cv::Size(64, 64), cv::Size(643, 481)}) {
    const cv::Mat bgr = random_bgr(size.width, size.height, CV_8UC3, unsigned(size.area()));
    cv::Mat smooth;
    cv::GaussianBlur(bgr, smooth, cv::Size(0, 0), 2.0);
    const cv::Mat gray = random_bgr(size.width, size.height, CV_8UC1, unsigned(size.area() + 1));
    std::vector<std::pair<std::string, std::vector<uint8_t>>> files = {
        {"baseline", encode(bgr, ".jpg")},
        {"smooth, quality 30", encode(smooth, ".jpg", {cv::IMWRITE_JPEG_QUALITY, 30})},
        {"progressive", encode(smooth, ".jpg", {cv::IMWRITE_JPEG_PROGRESSIVE, 1})},
        {"optimized", encode(bgr, ".jpg", {cv::IMWRITE_JPEG_OPTIMIZE, 1})},
        {"restart markers", encode(bgr, ".jpg", {cv::IMWRITE_JPEG_RST_INTERVAL, 3})},
        {"grey", encode(gray, ".jpg")},
        {"grey, progressive", encode(gray, ".jpg", {cv::IMWRITE_JPEG_PROGRESSIVE, 1})},
    };
    std::vector<uint8_t> rgb(size_t(size.area()) * 3), cmyk(size_t(size.area()) * 4);
    cv::RNG(9).fill(cv::Mat(1, int(rgb.size()), CV_8UC1, rgb.data()), cv::RNG::UNIFORM, 0, 255);
    cv::RNG(10).fill(cv::Mat(1, int(cmyk.size()), CV_8UC1, cmyk.data()), cv::RNG::UNIFORM, 0, 255);
    const int w = size.width, h = size.height;
    files.emplace_back("RGB, not YCbCr", libjpeg_encode(rgb, w, h, 3, JCS_RGB, JCS_RGB, false, 0));
    files.emplace_back("arithmetic coding", libjpeg_encode(rgb, w, h, 3, JCS_RGB, JCS_YCbCr, true, 0));
    files.emplace_back("restart every row", libjpeg_encode(rgb, w, h, 3, JCS_RGB, JCS_YCbCr, false, 1));
    for (const auto& [name, luma_h, luma_v] : {std::tuple("4:4:4", 1, 1), std::tuple("4:2:2", 2, 1),
                                               std::tuple("4:1:1", 4, 1), std::tuple("4:4:0", 1, 2)})
      files.emplace_back(name, libjpeg_encode(rgb, w, h, 3, JCS_RGB, JCS_YCbCr, false, 0, luma_h, luma_v));
    files.emplace_back("CMYK", libjpeg_encode(cmyk, w, h, 4, JCS_CMYK, JCS_CMYK, false, 0));
    files.emplace_back("YCCK", libjpeg_encode(cmyk, w, h, 4, JCS_CMYK, JCS_YCCK, false, 0));
    for (const auto& [kind, bytes] : files) {
      std::string printed;
      const std::vector<uint8_t> want = opencv_rgb(bytes, &printed);
      ASSERT_FALSE(want.empty()) << kind;
      ASSERT_EQ(printed, "") << kind;
      const scalehp::RgbImage got = scalehp::decode_image(bytes, "img");
      ASSERT_EQ(got.width, w) << kind;
      ASSERT_EQ(got.height, h) << kind;
      EXPECT_EQ(got.rgb, want) << kind << ", " << w << "x" << h;
      ++checked;
    }
  }
  EXPECT_EQ(checked, 4 * 16);
}

// A JPEG whose entropy-coded data is damaged decoded, with grey or garbled blocks,
// and only a "Corrupt JPEG data" line on stderr: it is refused with libjpeg's
// first warning, the line OpenCV printed. Where libjpeg finds nothing wrong, the
// engine decodes what OpenCV decodes, to the bit.
TEST(Image, CorruptJpegDataIsRefusedWithLibjpegsWarning) {
  cv::Mat smooth;
  cv::GaussianBlur(random_bgr(160, 120, CV_8UC3, 11), smooth, cv::Size(0, 0), 3.0);
  for (const bool progressive : {false, true}) {
    const std::vector<uint8_t> good =
        encode(smooth, ".jpg", {cv::IMWRITE_JPEG_PROGRESSIVE, progressive ? 1 : 0});
    // Where the entropy-coded data starts: after the first SOS segment.
    size_t scan = 2;
    while (!(good[scan] == 0xff && good[scan + 1] == 0xda))
      scan += 2 + size_t(good[scan + 2] << 8 | good[scan + 3]);
    scan += 2 + size_t(good[scan + 2] << 8 | good[scan + 3]);
    std::vector<uint8_t> cut = good;  // a run of the scan replaced by an RST marker
    cut[scan + 40] = 0xff;
    cut[scan + 41] = 0xd3;
    std::string printed;
    opencv_rgb(cut, &printed);
    EXPECT_EQ(printed, "Corrupt JPEG data: premature end of data segment\n") << progressive;
    EXPECT_EQ(error_of(cut),
              "img: corrupt JPEG data (libjpeg: Corrupt JPEG data: premature end of data segment)")
        << progressive;
    std::mt19937 rng(progressive ? 12 : 13);
    int refused = 0, decoded = 0;
    for (int trial = 0; trial < 300; ++trial) {
      std::vector<uint8_t> bad = good;
      for (int flips = 1 + int(rng() % 4); flips > 0; --flips)
        bad[scan + rng() % (bad.size() - scan - 2)] ^= uint8_t(1u << (rng() % 8));
      const std::vector<uint8_t> want = opencv_rgb(bad, &printed);
      const std::string error = error_of(bad);
      if (!printed.empty()) {  // libjpeg warned: refused with that warning
        ++refused;
        EXPECT_EQ(error, "img: corrupt JPEG data (libjpeg: " + printed.substr(0, printed.find('\n')) + ")")
            << trial;
      } else if (want.empty()) {  // a fatal error, which OpenCV does not print
        ++refused;
        EXPECT_EQ(error.rfind("img: a JPEG libjpeg cannot decode (", 0), 0u) << error;
      } else {
        ++decoded;
        ASSERT_EQ(error, "") << trial;
        EXPECT_EQ(scalehp::decode_image(bad, "img").rgb, want) << trial;
      }
    }
    EXPECT_GT(refused, 50) << progressive;
    EXPECT_GT(decoded, 0) << progressive;
  }
  // A fatal error in the markers after the last row (here a bogus segment length
  // before EOI) does not undo the image, in OpenCV or in the engine.
  std::vector<uint8_t> tail = encode(smooth, ".jpg");
  tail.insert(tail.end() - 2, {0xff, 0xfe, 0x00, 0x01});
  const std::vector<uint8_t> want = opencv_rgb(tail);
  ASSERT_FALSE(want.empty());
  EXPECT_EQ(scalehp::decode_image(tail, "img").rgb, want);
}

// A PNG written with libpng itself, for the kinds cv::imencode does not write:
// `rows` already packed as the PNG stores them (MSB first, 16-bit big-endian).
struct PngKind {
  int type, depth;
  bool interlaced;
  int palette = 0;      // entries, for PNG_COLOR_TYPE_PALETTE
  int transparent = 0;  // tRNS: alpha of the first `transparent` palette entries, or one colour key
};

std::vector<uint8_t> libpng_encode(const PngKind& k, int w, int h, const std::vector<uint8_t>& rows) {
  std::vector<uint8_t> out;
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
  png_infop info = png_create_info_struct(png);
  png_set_write_fn(
      png, &out,
      [](png_structp p, png_bytep data, size_t n) {
        auto* o = static_cast<std::vector<uint8_t>*>(png_get_io_ptr(p));
        o->insert(o->end(), data, data + n);
      },
      nullptr);
  png_set_IHDR(png, info, png_uint_32(w), png_uint_32(h), k.depth, k.type,
               k.interlaced ? PNG_INTERLACE_ADAM7 : PNG_INTERLACE_NONE, PNG_COMPRESSION_TYPE_DEFAULT,
               PNG_FILTER_TYPE_DEFAULT);
  std::vector<png_color> palette(size_t(k.palette));
  std::vector<png_byte> alpha(size_t(k.transparent));
  for (size_t i = 0; i < palette.size(); ++i)
    palette[i] = {png_byte(i * 37 + 5), png_byte(i * 91 + 17), png_byte(255 - i * 13)};
  for (size_t i = 0; i < alpha.size(); ++i) alpha[i] = png_byte(i * 53 + 9);
  if (k.palette) png_set_PLTE(png, info, palette.data(), k.palette);
  png_color_16 key{0, 7, 9, 11, 7};
  if (k.transparent)
    png_set_tRNS(png, info, alpha.data(), k.type == PNG_COLOR_TYPE_PALETTE ? k.transparent : 0, &key);
  png_write_info(png, info);
  const size_t stride = png_get_rowbytes(png, info);
  std::vector<png_bytep> pointers(static_cast<size_t>(h));
  for (int y = 0; y < h; ++y) pointers[size_t(y)] = const_cast<uint8_t*>(rows.data()) + size_t(y) * stride;
  png_write_image(png, pointers.data());
  png_write_end(png, info);
  png_destroy_write_struct(&png, &info);
  return out;
}

// The rows of a w x h image of kind `k`, random, as PNG stores them.
std::vector<uint8_t> png_rows(const PngKind& k, int w, int h, unsigned seed) {
  const int channels = k.type == PNG_COLOR_TYPE_RGB          ? 3
                       : k.type == PNG_COLOR_TYPE_RGB_ALPHA  ? 4
                       : k.type == PNG_COLOR_TYPE_GRAY_ALPHA ? 2
                                                             : 1;
  const size_t stride = (size_t(w) * channels * k.depth + 7) / 8;
  std::vector<uint8_t> rows(stride * size_t(h));
  std::mt19937 rng(seed);
  for (auto& b : rows) b = uint8_t(rng());
  if (k.type == PNG_COLOR_TYPE_PALETTE)  // indices within the palette
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x) {
        const size_t bit = size_t(x) * k.depth, at = size_t(y) * stride + bit / 8;
        const int shift = 8 - k.depth - int(bit % 8);
        const int index = int(rng() % unsigned(k.palette));
        rows[at] = uint8_t((rows[at] & ~(((1 << k.depth) - 1) << shift)) | (index << shift));
      }
  return rows;
}

// What cv::imdecode(IMREAD_UNCHANGED) makes of `bytes`, as it comes (BGR, BGRA or
// grey, 8 or 16 bits): empty where it decodes nothing. `printed`: what it printed.
cv::Mat opencv_raw(const std::vector<uint8_t>& bytes, std::string* printed) {
  testing::internal::CaptureStderr();
  cv::Mat img = cv::imdecode(bytes, cv::IMREAD_UNCHANGED);
  *printed = testing::internal::GetCapturedStderr();
  return img;
}

// OpenCV's Mat as the engine turns it into 8-bit RGB: 16 bits to 8 by rounding
// v / 257, grey replicated, BGR(A) to RGB with alpha dropped (engine/image.h).
std::vector<uint8_t> as_engine_rgb(const cv::Mat& img) {
  std::vector<uint8_t> rgb;
  const int n = img.channels();
  for (int y = 0; y < img.rows; ++y)
    for (int x = 0; x < img.cols; ++x)
      for (const int c : {2, 1, 0}) {
        const int from = n == 1 ? 0 : c;
        const uint32_t v =
            img.depth() == CV_16U ? img.ptr<uint16_t>(y)[x * n + from] : img.ptr<uint8_t>(y)[x * n + from];
        rgb.push_back(uint8_t(img.depth() == CV_16U ? (v + 128) / 257 : v));
      }
  return rgb;
}

// decode_image of `bytes` gives what cv::imdecode does, to the bit, and prints nothing.
void expect_decoded_as_opencv(const std::vector<uint8_t>& bytes, const std::string& what) {
  std::string printed;
  const cv::Mat want = opencv_raw(bytes, &printed);
  ASSERT_FALSE(want.empty()) << what;
  testing::internal::CaptureStderr();
  const scalehp::RgbImage got = scalehp::decode_image(bytes, "img");
  EXPECT_EQ(testing::internal::GetCapturedStderr(), "") << what << ": decoding printed";
  EXPECT_EQ(got.width, want.cols) << what;
  EXPECT_EQ(got.height, want.rows) << what;
  EXPECT_EQ(got.rgb, as_engine_rgb(want)) << what;
}

uint32_t be32(const std::vector<uint8_t>& b, size_t at) {
  return uint32_t(b[at]) << 24 | uint32_t(b[at + 1]) << 16 | uint32_t(b[at + 2]) << 8 | b[at + 3];
}

// The engine decodes PNG with libpng itself, and gets OpenCV's pixels to the bit:
// every colour type and bit depth, palettes with and without transparency,
// colour keys, interlacing, at awkward sizes.
TEST(Image, PngDecodesAsOpenCvDecodesIt) {
  const std::vector<PngKind> kinds = {
      {PNG_COLOR_TYPE_GRAY, 1, false},          {PNG_COLOR_TYPE_GRAY, 2, false},
      {PNG_COLOR_TYPE_GRAY, 4, true},           {PNG_COLOR_TYPE_GRAY, 8, false},
      {PNG_COLOR_TYPE_GRAY, 16, true},          {PNG_COLOR_TYPE_GRAY, 8, false, 0, 1},
      {PNG_COLOR_TYPE_GRAY_ALPHA, 8, false},    {PNG_COLOR_TYPE_GRAY_ALPHA, 16, false},
      {PNG_COLOR_TYPE_RGB, 8, false},           {PNG_COLOR_TYPE_RGB, 8, true},
      {PNG_COLOR_TYPE_RGB, 16, false},          {PNG_COLOR_TYPE_RGB, 8, false, 0, 1},
      {PNG_COLOR_TYPE_RGB, 16, true, 0, 1},     {PNG_COLOR_TYPE_RGB_ALPHA, 8, false},
      {PNG_COLOR_TYPE_RGB_ALPHA, 16, true},     {PNG_COLOR_TYPE_PALETTE, 1, false, 2},
      {PNG_COLOR_TYPE_PALETTE, 2, false, 4, 3}, {PNG_COLOR_TYPE_PALETTE, 4, true, 13},
      {PNG_COLOR_TYPE_PALETTE, 8, false, 200},  {PNG_COLOR_TYPE_PALETTE, 8, true, 256, 100},
  };
  int checked = 0;
  for (const cv::Size size : {cv::Size(1, 1), cv::Size(17, 9), cv::Size(301, 203)}) {
    for (size_t i = 0; i < kinds.size(); ++i) {
      const PngKind& k = kinds[i];
      const std::string what =
          "kind " + std::to_string(i) + ", " + std::to_string(size.width) + "x" + std::to_string(size.height);
      expect_decoded_as_opencv(
          libpng_encode(k, size.width, size.height, png_rows(k, size.width, size.height, unsigned(i + 1))),
          what);
      ++checked;
    }
    for (const int type : {CV_8UC1, CV_8UC3, CV_8UC4, CV_16UC1, CV_16UC3, CV_16UC4}) {
      expect_decoded_as_opencv(encode(random_bgr(size.width, size.height, type, 3), ".png"), "cv::imencode");
      ++checked;
    }
    expect_decoded_as_opencv(
        encode(random_bgr(size.width, size.height, CV_8UC1, 4), ".png", {cv::IMWRITE_PNG_BILEVEL, 1}),
        "bilevel");
    ++checked;
  }
  EXPECT_EQ(checked, 3 * 27);
}

// A damaged PNG is refused with libpng's reason, which OpenCV printed before its
// own vaguer line; libpng's warnings (benign by its rule: here a bad CRC in an
// ancillary chunk) are not printed, and the image decodes as OpenCV decodes it.
TEST(Image, DamagedPngIsRefusedWithLibpngsReason) {
  cv::Mat smooth;
  cv::GaussianBlur(random_bgr(160, 120, CV_8UC3, 15), smooth, cv::Size(0, 0), 3.0);
  const std::vector<uint8_t> good = encode(smooth, ".png");
  // The first IDAT chunk's data.
  size_t idat = 8;
  while (std::memcmp(&good[idat + 4], "IDAT", 4) != 0) idat += 12 + be32(good, idat);
  const size_t begin = idat + 8, end = begin + be32(good, idat);
  std::mt19937 rng(16);
  int refused = 0;
  for (int trial = 0; trial < 200; ++trial) {
    std::vector<uint8_t> bad = good;
    bad[begin + rng() % (end - begin)] ^= uint8_t(1u << (rng() % 8));
    std::string printed;
    const cv::Mat want = opencv_raw(bad, &printed);
    const std::string error = error_of(bad);
    if (want.empty()) {
      ++refused;
      const size_t at = printed.find("libpng error: ");
      ASSERT_NE(at, std::string::npos) << printed;
      const std::string reason = printed.substr(at + 14, printed.find('\n', at) - at - 14);
      EXPECT_EQ(error, "img: a PNG libpng cannot decode (" + reason + ")") << trial;
    } else {
      EXPECT_EQ(error, "") << trial;
      expect_decoded_as_opencv(bad, "trial " + std::to_string(trial));
    }
  }
  EXPECT_GT(refused, 100);
  // A tEXt chunk with a bad CRC, before IEND: OpenCV prints libpng's warning.
  std::vector<uint8_t> text = good;
  const uint8_t chunk[] = {0, 0, 0, 5, 't', 'E', 'X', 't', 'a', 0, 'b', 'c', 'd', 1, 2, 3, 4};
  text.insert(text.end() - 12, chunk, chunk + sizeof chunk);
  std::string printed;
  ASSERT_FALSE(opencv_raw(text, &printed).empty());
  EXPECT_NE(printed.find("libpng warning: tEXt: CRC error"), std::string::npos) << printed;
  expect_decoded_as_opencv(text, "tEXt with a bad CRC");
}

// The byte strings one after another.
std::vector<uint8_t> joined(std::initializer_list<const std::vector<uint8_t>*> parts) {
  size_t size = 0;
  for (const auto* p : parts) size += p->size();
  std::vector<uint8_t> out(size);
  size_t at = 0;
  for (const auto* p : parts) {
    if (!p->empty()) std::memcpy(out.data() + at, p->data(), p->size());
    at += p->size();
  }
  return out;
}

// A JPEG with data after its EOI (a phone's "motion photo" appends its video
// there, megabytes of it) decodes as the JPEG alone does: it was refused as
// truncated, since its last 4 KiB held no EOI. A JPEG cut short is still refused,
// even where an EXIF thumbnail early in the file holds an EOI of its own.
TEST(Image, JpegWithDataAfterItsEndDecodesAndACutOneIsRefused) {
  cv::Mat smooth;
  cv::GaussianBlur(random_bgr(400, 300, CV_8UC3, 17), smooth, cv::Size(0, 0), 1.0);
  std::mt19937 rng(18);
  const uint8_t box[16] = {0, 0, 0, 0x18, 'f', 't', 'y', 'p', 'm', 'p', '4', '2', 0xff, 0xd8, 0xff, 0xd9};
  std::vector<uint8_t> video(300016);
  std::memcpy(video.data(), box, sizeof box);
  for (size_t i = sizeof box; i < video.size(); ++i)
    video[i] = uint8_t(rng() % 255);  // no 0xff: no EOI at its end
  const std::vector<uint8_t> thumbnail = encode(random_bgr(40, 30, CV_8UC3, 19), ".jpg");
  for (const bool progressive : {false, true}) {
    const std::vector<uint8_t> jpeg =
        encode(smooth, ".jpg", {cv::IMWRITE_JPEG_PROGRESSIVE, progressive ? 1 : 0});
    const std::vector<uint8_t> motion = joined({&jpeg, &video});
    const scalehp::RgbImage alone = scalehp::decode_image(jpeg, "img");
    EXPECT_EQ(scalehp::decode_image(motion, "img").rgb, alone.rgb) << progressive;
    // The thumbnail's bytes in an APP1 segment after SOI, the way EXIF carries one.
    const size_t len = thumbnail.size() + 2;
    const std::vector<uint8_t> app1 = {0xff, 0xd8, 0xff, 0xe1, uint8_t(len >> 8), uint8_t(len)};
    const std::vector<uint8_t> rest(jpeg.begin() + 2, jpeg.end());
    const std::vector<uint8_t> with_thumbnail = joined({&app1, &thumbnail, &rest});
    EXPECT_EQ(scalehp::decode_image(with_thumbnail, "img").rgb, alone.rgb) << progressive;
    for (const std::vector<uint8_t>* file :
         {&jpeg, static_cast<const std::vector<uint8_t>*>(&with_thumbnail)})
      for (const size_t keep : {file->size() - 2, file->size() - 100, file->size() / 2}) {
        ASSERT_GT(keep, thumbnail.size() + 4096 + 6);  // its EOI is not in the last 4 KiB
        const std::vector<uint8_t> cut(file->begin(), file->begin() + long(keep));
        EXPECT_EQ(error_of(cut), "img: truncated JPEG (no end-of-image marker)")
            << progressive << " " << keep;
        const std::vector<uint8_t> more(video.begin() + 16, video.end());
        const std::vector<uint8_t> cut_then_more = joined({&cut, &more});  // still cut
        EXPECT_NE(error_of(cut_then_more), "") << progressive << " " << keep;
      }
  }
}

}  // namespace
