// The parsers of files a user hands the engine (images, model files, .npy, and
// the JSON lists of intrinsics, poses and boxes that eval reads),
// built with AddressSanitizer and UndefinedBehaviorSanitizer and fed
// deterministic mutations of valid files: each must decode or throw
// InputError. An out-of-bounds read, an overflow or any other undefined
// behaviour aborts the run (-fno-sanitize-recover=all), and any other exception
// fails the test.
#include <gtest/gtest.h>

#include <cstring>
#include <fstream>
#include <iterator>
#include <limits>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <random>
#include <string>
#include <tuple>
#include <vector>

#include "error.h"
#include "hand_json.h"
#include "image.h"
#include "model_file.h"
#include "npy.h"

namespace {

using scalehp::InputError;

// Runs `parse`, counting a refusal; anything but InputError is a failure naming `what`.
template <typename F>
void expect_decoded_or_refused(F parse, const std::string& what, long* refused) {
  try {
    parse();
  } catch (const InputError&) {
    ++*refused;
  } catch (const std::exception& e) {
    ADD_FAILURE() << what << ": " << e.what();
  }
}

TEST(SanitizedParsers, MutatedImageHeaders) {
  cv::Mat rgb(23, 37, CV_8UC3), rgba(23, 37, CV_8UC4), gray(61, 3, CV_8UC1), deep(5, 9, CV_16UC3),
      fp(5, 9, CV_32FC3), wide(40, 50, CV_8UC3);  // JPEG 2000: 32 pixels a side at least
  cv::randu(rgb, 0, 255), cv::randu(rgba, 0, 255), cv::randu(gray, 0, 255), cv::randu(deep, 0, 65535);
  cv::randu(wide, 0, 255);
  cv::randu(fp, 0, 1);
  std::vector<std::vector<uint8_t>> seeds;
  for (const auto& [ext, img, quality] :
       {std::tuple{".png", rgb, 0}, {".png", deep, 0},   {".jpg", rgb, 0},  {".jpg", gray, 0},
        {".bmp", rgb, 0},           {".bmp", rgba, 0},   {".bmp", gray, 0}, {".webp", rgb, 90},
        {".webp", rgb, 101},        {".webp", rgba, 90}, {".tiff", rgb, 0}, {".tiff", deep, 0},
        {".ppm", rgb, 0},           {".pgm", gray, 0},   {".pbm", gray, 0}, {".pfm", fp, 0},
        {".ras", rgb, 0},           {".hdr", fp, 0},     {".exr", fp, 0},   {".jp2", wide, 0}}) {
    std::vector<uint8_t> b;
    std::vector<int> params;
    if (quality) params = {cv::IMWRITE_WEBP_QUALITY, quality};
    ASSERT_TRUE(cv::imencode(ext, img, b, params)) << ext;
    seeds.push_back(b);
  }
  std::mt19937 rng(1);
  long refused = 0;
  const int cases = 30000;
  for (int it = 0; it < cases; ++it) {
    std::vector<uint8_t> b = seeds[rng() % seeds.size()];
    for (int k = 1 + int(rng() % 6); k > 0; --k) {  // mostly in the header, sometimes anywhere
      const size_t span = rng() % 4 ? std::min<size_t>(b.size(), 64) : b.size();
      b[rng() % span] = uint8_t(rng());
    }
    if (rng() % 3 == 0) b.resize(rng() % (b.size() + 1));
    int64_t w = 0, h = 0;
    scalehp::peek_image_size(b, &w, &h);
    expect_decoded_or_refused([&] { scalehp::decode_image(b, "img"); }, "case " + std::to_string(it),
                              &refused);
  }
  EXPECT_GT(refused, cases / 4);  // the mutations do reach the checks
  EXPECT_LT(refused, cases);
}

TEST(SanitizedParsers, MutatedModelFileHeaders) {
  std::ifstream f(std::string(SCALEHP_TEST_DATA) + "/golden/tiny/model.safetensors", std::ios::binary);
  const std::vector<uint8_t> file((std::istreambuf_iterator<char>(f)), {});
  ASSERT_GT(file.size(), 8u);
  uint64_t n = 0;
  std::memcpy(&n, file.data(), 8);
  ASSERT_LT(n, file.size());
  const nlohmann::json head = nlohmann::json::parse(file.begin() + 8, file.begin() + 8 + long(n));
  const std::vector<uint8_t> data(file.begin() + 8 + long(n), file.end());
  std::vector<std::string> names;
  for (const auto& [k, v] : head.items())
    if (k != "__metadata__") names.push_back(k);
  const int64_t extremes[] = {-1,        0,         1,
                              2,         3,         7,
                              255,       65535,     (1LL << 31) - 1,
                              1LL << 32, 1LL << 53, std::numeric_limits<int64_t>::max()};
  const char* dtypes[] = {"F32", "F16", "BF16", "I32", "I64", "BOOL", "F64", "U8", "", "f32"};
  std::mt19937_64 rng(3);
  long refused = 0, read = 0;
  const int cases = 1000;
  for (int it = 0; it < cases; ++it) {
    nlohmann::json h = head;
    for (int k = 1 + int(rng() % 3); k > 0; --k) {
      nlohmann::json& t = h[names[rng() % names.size()]];
      switch (rng() % 6) {
        case 0:
          t["data_offsets"][rng() % 2] = extremes[rng() % 12];
          break;
        case 1:
          if (nlohmann::json& o = t["data_offsets"][rng() % 2]; o.is_number_integer())
            o = o.get<int64_t>() + int64_t(rng() % 9) - 4;
          break;
        case 2:
          if (!t["shape"].empty()) t["shape"][rng() % t["shape"].size()] = extremes[rng() % 12];
          break;
        case 3:
          t["dtype"] = dtypes[rng() % 10];
          break;
        case 4:
          t["shape"].push_back(extremes[rng() % 12]);
          break;
        default:
          if (rng() % 2)
            t["shape"] = nlohmann::json::array();
          else
            t["data_offsets"] = nlohmann::json::array({0});
      }
    }
    const std::string text = h.dump();
    std::vector<uint8_t> b(8);
    const uint64_t len = text.size();
    std::memcpy(b.data(), &len, 8);
    b.insert(b.end(), text.begin(), text.end());
    const size_t keep = rng() % 5 ? data.size() : size_t(rng() % (data.size() + 1));
    b.insert(b.end(), data.begin(), data.begin() + long(keep));
    expect_decoded_or_refused(
        [&] {
          const scalehp::ModelFile m = scalehp::ModelFile::parse(b, "m");
          for (const std::string& name : m.names()) {
            const scalehp::TensorInfo& t = m.info(name);
            const bool ints = t.dtype == scalehp::StoredDType::I32 || t.dtype == scalehp::StoredDType::I64 ||
                              t.dtype == scalehp::StoredDType::BOOL;
            expect_decoded_or_refused(
                [&] {
                  if (ints)
                    m.ints(name, t.shape);
                  else
                    m.floats(name, t.shape);
                  ++read;
                },
                "case " + std::to_string(it) + " " + name, &refused);
          }
        },
        "case " + std::to_string(it), &refused);
  }
  EXPECT_GT(refused, cases / 2);
  EXPECT_GT(read, 0);
}

TEST(SanitizedParsers, MutatedNpyHeaders) {
  const std::string heads[] = {"{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), }",
                               "{'descr': '<i8', 'fortran_order': False, 'shape': (12,), }",
                               "{'descr': '<i4', 'fortran_order': False, 'shape': (), }",
                               "{'descr': '<f4', 'fortran_order': False, 'shape': (0, 5), }"};
  const char* pieces[] = {"(",          ")", ",",     " ",     "'",   "3",    "-1",    "99999999999999999999",
                          "4294967296", "0", "descr", "shape", "<f4", "True", "False", "{",
                          "}",          ":", "L",     "\n"};
  const std::string path = ::testing::TempDir() + "sanitized_parsers.npy";
  std::mt19937 rng(5);
  long refused = 0;
  const int cases = 6000;
  for (int it = 0; it < cases; ++it) {
    std::string h = heads[rng() % 4];
    for (int k = 1 + int(rng() % 4); k > 0; --k) {
      const size_t at = rng() % (h.size() + 1);
      if (rng() % 2)
        h.insert(at, pieces[rng() % 20]);
      else if (at < h.size())
        h.erase(at, 1 + rng() % 3);
    }
    std::string file = std::string("\x93NUMPY\x01\x00", 8);
    const size_t len = h.size() + 1;
    file += char(len & 0xff), file += char(len >> 8 & 0xff);
    file += h + "\n";
    for (size_t i = rng() % 100; i > 0; --i) file += char(rng());
    if (rng() % 7 == 0) file[6] = char(rng() % 4);  // other format versions
    if (rng() % 9 == 0) file.resize(rng() % (file.size() + 1));
    std::ofstream(path, std::ios::binary) << file;
    expect_decoded_or_refused([&] { scalehp::read_npy(path); }, "case " + std::to_string(it) + ": " + h,
                              &refused);
  }
  EXPECT_GT(refused, cases / 2);
  EXPECT_LT(refused, cases);
}

// A value of another type or at a limit, for a mutated JSON document.
nlohmann::json odd_value(std::mt19937_64& rng) {
  switch (rng() % 10) {
    case 0:
      return nullptr;
    case 1:
      return "x";
    case 2:
      return nlohmann::json::array();
    case 3:
      return nlohmann::json::object();
    case 4:
      return std::numeric_limits<double>::max();
    case 5:
      return -0.0;
    case 6:
      return std::numeric_limits<int64_t>::min();
    case 7:
      return nlohmann::json::array({1, 2});
    case 8:
      return std::numeric_limits<uint64_t>::max();
    default:
      return double(rng() % 1000) / 7;
  }
}

// One edit somewhere in `j`: a value replaced, an element removed or added.
void mutate(nlohmann::json& j, std::mt19937_64& rng) {
  if (j.is_array() && !j.empty()) {
    const size_t i = rng() % j.size();
    switch (rng() % 5) {
      case 0:
        j[i] = odd_value(rng);
        break;
      case 1:
        j.erase(i);
        break;
      case 2:
        j.push_back(odd_value(rng));
        break;
      default:
        mutate(j[i], rng);
    }
  } else if (j.is_object() && !j.empty()) {
    auto it = j.begin();
    std::advance(it, long(rng() % j.size()));
    if (rng() % 3)
      mutate(*it, rng);
    else
      *it = odd_value(rng);
  } else {
    j = odd_value(rng);
  }
}

TEST(SanitizedParsers, MutatedJsonLists) {
  using nlohmann::json;
  json K = json::array(), xyz = json::array(), boxes = json::array(), verts = json::array();
  for (int i = 0; i < 3; ++i) {
    K.push_back({{500.0, 0, 320}, {0, 500.0, 240}, {0, 0, 1}});
    json pose = json::array();
    for (int j = 0; j < 21; ++j) pose.push_back({0.01 * j, 0.02, 0.5});
    xyz.push_back(pose);
    boxes.push_back(json::array({{1, 2, 30, 40}, {5, 5, 9, 9}}));
    verts.push_back(json::array({{0, 0, 0.5}}));
  }
  const json documents[] = {K, xyz, boxes, json::array({xyz, verts})};  // the last: a submission
  const std::string path = ::testing::TempDir() + "sanitized_parsers.json";
  std::mt19937_64 rng(9);
  long refused = 0;
  const int cases = 8000;
  for (int it = 0; it < cases; ++it) {
    const int which = int(rng() % 4);
    json d = documents[which];
    for (int k = 1 + int(rng() % 3); k > 0; --k) mutate(d, rng);
    std::ofstream(path) << d.dump();
    expect_decoded_or_refused(
        [&] {
          if (which == 0)
            scalehp::json_io::load_K_list(path);
          else if (which == 2)
            scalehp::json_io::load_box_lists(path);
          else
            scalehp::json_io::load_xyz_list(path, /*allow_submission=*/true);
        },
        "case " + std::to_string(it) + ": " + d.dump(), &refused);
  }
  EXPECT_GT(refused, cases / 2);
  EXPECT_LT(refused, cases);
}

}  // namespace
