// Decoding (every kind of bad file refused), the long-edge resize against
// OpenCV's float bilinear resize, and the intrinsics under resizing.
#include <gtest/gtest.h>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>

#include "error.h"
#include "image.h"

namespace {

using scalehp::InputError;

cv::Mat random_bgr(int w, int h, int type, unsigned seed) {
  cv::Mat m(h, w, type);
  cv::RNG rng(seed);
  rng.fill(m, cv::RNG::UNIFORM, 0, CV_MAT_DEPTH(type) == CV_16U ? 65535 : 255);
  return m;
}

std::vector<uint8_t> encode(const cv::Mat& m, const std::string& ext) {
  std::vector<uint8_t> buf;
  cv::imencode(ext, m, buf);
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

}  // namespace
