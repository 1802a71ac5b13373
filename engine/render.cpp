#include "render.h"

#include <png.h>
#include <zlib.h>

#include <algorithm>
#include <cmath>
#include <csetjmp>
#include <cstdio>
#include <opencv2/imgproc.hpp>
#include <string>

#include "error.h"
#include "number_text.h"

namespace scalehp {
namespace {

// Per finger (thumb, index, middle, ring, little), BGR.
const cv::Scalar kFingerColours[5] = {{60, 60, 230}, {40, 200, 240}, {60, 200, 60}, {230, 160, 40}, {200, 60, 200}};

cv::Scalar bone_colour(int bone) { return kFingerColours[bone / 4]; }

void put_label(cv::Mat& img, const std::string& text, cv::Point at, double size) {
  int base = 0;
  const cv::Size ts = cv::getTextSize(text, cv::FONT_HERSHEY_SIMPLEX, size, 1, &base);
  at.x = std::clamp(at.x, 0, std::max(0, img.cols - ts.width));
  at.y = std::clamp(at.y, ts.height + 2, std::max(ts.height + 2, img.rows - 2));
  cv::rectangle(img, {at.x, at.y - ts.height - 2}, {at.x + ts.width, at.y + base}, {0, 0, 0}, cv::FILLED);
  cv::putText(img, text, at, cv::FONT_HERSHEY_SIMPLEX, size, {255, 255, 255}, 1, cv::LINE_AA);
}

}  // namespace

cv::Mat draw_overlay(const RgbImage& image, const std::vector<HandResult>& hands) {
  check_image(image, "overlay image");
  cv::Mat rgb(image.height, image.width, CV_8UC3, const_cast<uint8_t*>(image.rgb.data()));
  cv::Mat out;
  cv::cvtColor(rgb, out, cv::COLOR_RGB2BGR);
  const double unit = std::max(1.0, std::max(image.width, image.height) / 400.0);
  const int thick = std::max(1, int(std::lround(unit)));
  for (const HandResult& h : hands) {
    cv::rectangle(out, cv::Point2d(h.box[0], h.box[1]), cv::Point2d(h.box[2], h.box[3]), {255, 255, 255}, thick,
                  cv::LINE_AA);
    for (int b = 0; b < int(kBones.size()); ++b) {
      const auto& p = h.joints_2d[kBones[b][0]];
      const auto& q = h.joints_2d[kBones[b][1]];
      cv::line(out, cv::Point2d(p[0], p[1]), cv::Point2d(q[0], q[1]), bone_colour(b), thick + 1, cv::LINE_AA);
    }
    for (const auto& j : h.joints_2d)
      cv::circle(out, cv::Point2d(j[0], j[1]), thick + 1, {255, 255, 255}, cv::FILLED, cv::LINE_AA);
    const std::string text =
        format_fixed(h.score, 2) + "  s=" + format_fixed(h.scale * 1e3, 1) + "mm  " +
        (h.degenerate ? "depth unknown" : "z=" + format_fixed(h.root_cam[2] * 1e3, 0) + "mm");
    put_label(out, text, cv::Point(int(h.box[0]), int(h.box[1]) - 3), 0.4 * unit);
  }
  return out;
}

cv::Mat draw_metric_views(const std::vector<HandResult>& hands) {
  constexpr int kPanel = 360, kMargin = 40;
  cv::Mat out(kPanel + 2 * kMargin, 3 * kPanel + 4 * kMargin, CV_8UC3, cv::Scalar(255, 255, 255));
  // Each view: which camera axes go right and down, and its title.
  struct View {
    int right, down;
    const char* title;
  };
  const View views[3] = {{0, 1, "front (x right, y down)"}, {2, 1, "side (z right, y down)"}, {0, 2, "top (x right, z down)"}};

  std::vector<const HandResult*> shown;
  for (const HandResult& h : hands) {  // beyond 1e15 m a double's millimetres lose their digits
    bool drawable = true;
    for (const auto& j : h.joints_cam)
      for (double c : j) drawable = drawable && std::abs(c) <= 1e15;
    if (!h.degenerate && drawable) shown.push_back(&h);
  }
  for (int v = 0; v < 3; ++v) {
    const cv::Rect panel(kMargin + v * (kPanel + kMargin), kMargin, kPanel, kPanel);
    cv::rectangle(out, panel, {180, 180, 180}, 1);
    cv::putText(out, views[v].title, {panel.x, panel.y - 10}, cv::FONT_HERSHEY_SIMPLEX, 0.45, {0, 0, 0}, 1, cv::LINE_AA);
    if (shown.empty()) {
      cv::putText(out, "no hand with a metric pose", {panel.x + 60, panel.y + kPanel / 2}, cv::FONT_HERSHEY_SIMPLEX, 0.45,
                  {0, 0, 0}, 1, cv::LINE_AA);
      continue;
    }
    // A square window in millimetres around all shown joints, rounded up to a 50 mm grid.
    double lo[2] = {1e300, 1e300}, hi[2] = {-1e300, -1e300};
    for (const HandResult* h : shown)
      for (const auto& j : h->joints_cam)
        for (int a = 0; a < 2; ++a) {
          const double mm = j[a == 0 ? views[v].right : views[v].down] * 1e3;
          lo[a] = std::min(lo[a], mm);
          hi[a] = std::max(hi[a], mm);
        }
    const double span = std::max({hi[0] - lo[0], hi[1] - lo[1], 100.0}) * 1.15;
    // 50, 100 or 200 mm; past 2.4 m of window on in 1-2-5 steps (500, 1000, 2000, 5000 mm, ...),
    // so that a hand solved kilometres away draws a dozen lines, not millions.
    double grid = span > 600 ? 200 : span > 300 ? 100 : 50;
    for (int k = 0; span / grid > 12; ++k) grid *= k % 3 == 0 ? 2.5 : 2;
    const double c0 = 0.5 * (lo[0] + hi[0]), c1 = 0.5 * (lo[1] + hi[1]);
    const double px_per_mm = kPanel / span;
    auto to_px = [&](double a, double b) {
      return cv::Point2d(panel.x + (a - c0) * px_per_mm + kPanel / 2.0, panel.y + (b - c1) * px_per_mm + kPanel / 2.0);
    };
    // The grid's lines at g0 + k grid, counted: far from the origin, g += grid may not move g.
    const auto lines = [&](double centre, const auto& draw) {
      const double g0 = std::floor((centre - span / 2) / grid) * grid;
      for (int k = 0; k <= int(span / grid) + 1; ++k) {
        const double g = g0 + k * grid;
        if (g <= centre + span / 2) draw(g, format_fixed(g == 0 ? 0.0 : g, 0));
      }
    };
    lines(c0, [&](double g, const std::string& label) {
      const int x = int(to_px(g, c1).x);
      if (x < panel.x || x > panel.x + kPanel) return;
      cv::line(out, {x, panel.y}, {x, panel.y + kPanel}, {225, 225, 225}, 1);
      cv::putText(out, label, {x - 12, panel.y + kPanel + 14}, cv::FONT_HERSHEY_SIMPLEX, 0.33, {90, 90, 90},
                  1, cv::LINE_AA);
    });
    lines(c1, [&](double g, const std::string& label) {
      const int y = int(to_px(c0, g).y);
      if (y < panel.y || y > panel.y + kPanel) return;
      cv::line(out, {panel.x, y}, {panel.x + kPanel, y}, {225, 225, 225}, 1);
      cv::putText(out, label, {panel.x - 36, y + 4}, cv::FONT_HERSHEY_SIMPLEX, 0.33, {90, 90, 90}, 1,
                  cv::LINE_AA);
    });
    for (const HandResult* h : shown) {
      for (int b = 0; b < int(kBones.size()); ++b) {
        const auto& p = h->joints_cam[kBones[b][0]];
        const auto& q = h->joints_cam[kBones[b][1]];
        cv::line(out, to_px(p[views[v].right] * 1e3, p[views[v].down] * 1e3),
                 to_px(q[views[v].right] * 1e3, q[views[v].down] * 1e3), bone_colour(b), 2, cv::LINE_AA);
      }
      for (const auto& j : h->joints_cam)
        cv::circle(out, to_px(j[views[v].right] * 1e3, j[views[v].down] * 1e3), 2, {40, 40, 40}, cv::FILLED, cv::LINE_AA);
    }
  }
  cv::putText(out, "camera frame, millimetres", {kMargin, out.rows - 8}, cv::FONT_HERSHEY_SIMPLEX, 0.4, {90, 90, 90}, 1,
              cv::LINE_AA);
  return out;
}

namespace {

void png_append(png_structp png, png_bytep data, png_size_t size) {
  auto* out = static_cast<std::vector<uint8_t>*>(png_get_io_ptr(png));
  out->insert(out->end(), data, data + size);
}

void png_failed(png_structp png, png_const_charp message) {
  *static_cast<std::string*>(png_get_error_ptr(png)) = message;
  png_longjmp(png, 1);
}

void png_warned(png_structp, png_const_charp) {}

}  // namespace

std::vector<uint8_t> encode_png(const cv::Mat& bgr) {
  if (bgr.type() != CV_8UC3 || bgr.empty()) throw Error("encode_png: the picture is not 8-bit BGR");
  std::vector<uint8_t> out;
  std::string error;
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, &error, png_failed, png_warned);
  png_infop info = png ? png_create_info_struct(png) : nullptr;
  if (!info) {
    png_destroy_write_struct(&png, nullptr);
    throw Error("encode_png: libpng could not start (out of memory)");
  }
  // Nothing with a destructor is made between here and the end: a longjmp skips them.
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_write_struct(&png, &info);
    throw Error("encode_png: libpng failed (" + error + ")");
  }
  png_set_write_fn(png, &out, png_append, nullptr);
  png_set_filter(png, PNG_FILTER_TYPE_BASE, PNG_FILTER_SUB);
  png_set_compression_level(png, Z_BEST_SPEED);
  png_set_compression_strategy(png, Z_RLE);
  png_set_IHDR(png, info, png_uint_32(bgr.cols), png_uint_32(bgr.rows), 8, PNG_COLOR_TYPE_RGB,
               PNG_INTERLACE_NONE, PNG_COMPRESSION_TYPE_BASE, PNG_FILTER_TYPE_BASE);
  png_write_info(png, info);
  png_set_bgr(png);
  for (int y = 0; y < bgr.rows; ++y) png_write_row(png, bgr.ptr<png_byte>(y));
  png_write_end(png, info);
  png_destroy_write_struct(&png, &info);
  return out;
}

}  // namespace scalehp
