// The engine in an application that set a locale whose decimal point is a comma (Qt sets the
// user's at start, and German, French or Russian users have one): the graph's number
// attributes ("scale=0.25") were read with strtod, which reads the C locale's decimal
// point, so no model could be built on either backend ("attribute scale=0.25 is not a
// number"). Built and run so, an engine gives the bits of one built in the "C" locale.
#include <gtest/gtest.h>
#include <unistd.h>

#include <clocale>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <locale>
#include <string>
#include <vector>

#include "metrics.h"
#include "number_text.h"
#include "op.h"
#include "render.h"
#include "scalehp.h"
#include "solver.h"

namespace scalehp {
namespace {

namespace fs = std::filesystem;

std::vector<HandResult> run_sample(const std::string& backend) {
  const std::string models = std::string(SCALEHP_SOURCE_DIR) + "/models/";
  EngineOptions o;
  o.backend = backend;
  Engine engine(Model::load(models + "scalehp-small.safetensors"), o);
  return engine.run(load_image(models + "samples/two_hands.jpg"), {600.0, 600.0, 255.5, 204.5});
}

// de_DE.UTF-8 compiled from the `locales` package's definitions into a folder of
// this test's (LOCPATH), so that nothing outside it is needed or changed; "" where
// that cannot be had.
std::string comma_locale(const fs::path& dir) {
  if (!fs::exists("/usr/share/i18n/locales/de_DE")) return "";
  fs::create_directories(dir);
  const std::string cmd =
      "localedef -i de_DE -f UTF-8 '" + (dir / "de_DE.UTF-8").string() + "' > /dev/null 2>&1";
  if (std::system(cmd.c_str()) != 0 && !fs::exists(dir / "de_DE.UTF-8" / "LC_NUMERIC")) return "";
  ::setenv("LOCPATH", dir.c_str(), 1);
  return "de_DE.UTF-8";
}

// Runs `f` under de_DE.UTF-8, set for C and C++ as some applications set both, and the
// "C" locale again after it, whatever it throws. False where the locale cannot be had;
// `shown` is what printf makes of 0.25 under it.
bool in_comma_locale(const std::function<void()>& f, std::string* shown) {
  const fs::path dir = fs::temp_directory_path() / ("scalehp_locale_" + std::to_string(::getpid()));
  const std::string name = comma_locale(dir);
  if (name.empty() || !std::setlocale(LC_ALL, name.c_str())) {
    fs::remove_all(dir);
    return false;
  }
  std::locale::global(std::locale(name));
  char b[16];
  std::snprintf(b, sizeof b, "%.2f", 0.25);
  *shown = b;
  const auto restore = [&] {
    std::locale::global(std::locale::classic());
    std::setlocale(LC_ALL, "C");
    fs::remove_all(dir);
  };
  try {
    f();
  } catch (...) {
    restore();
    throw;
  }
  restore();
  return true;
}

constexpr const char* kNoLocale = "no de_DE locale to be had (the locales package and localedef)";

TEST(Locale, AnEngineUnderADecimalCommaLocaleGivesTheResultsOfTheCLocale) {
  const std::string models = std::string(SCALEHP_SOURCE_DIR) + "/models/";
  if (!std::ifstream(models + "scalehp-small.safetensors")) GTEST_SKIP() << "no bundled model";
  const std::vector<HandResult> cpu = run_sample("cpu"), vulkan = run_sample("vulkan");
  std::vector<HandResult> cpu_here, vulkan_here;
  std::string error, shown;
  const bool had = in_comma_locale(
      [&] {
        // Attributes are read in the "C" locale's terms whatever the application's.
        Attrs a{{"scale", "0.25"}, {"eps", "1e-05"}, {"comma", "0,25"}};
        EXPECT_EQ(a.f("scale"), 0.25);
        EXPECT_EQ(a.f("eps"), 1e-05);
        EXPECT_THROW(a.f("comma"), InputError);
        try {
          cpu_here = run_sample("cpu");
          vulkan_here = run_sample("vulkan");
        } catch (const std::exception& e) {
          error = e.what();
        }
      },
      &shown);
  if (!had) GTEST_SKIP() << kNoLocale;
  ASSERT_EQ(shown, "0,25") << "the locale prints 0.25 as " << shown;
  ASSERT_EQ(error, "");
  ASSERT_EQ(cpu_here.size(), cpu.size());
  ASSERT_EQ(vulkan_here.size(), vulkan.size());
  for (size_t k = 0; k < cpu.size(); ++k) {
    EXPECT_EQ(cpu_here[k].joints_cam, cpu[k].joints_cam) << k;
    EXPECT_EQ(cpu_here[k].score, cpu[k].score) << k;
  }
  for (size_t k = 0; k < vulkan.size(); ++k) EXPECT_EQ(vulkan_here[k].joints_cam, vulkan[k].joints_cam) << k;
}

// Text the library writes, in error messages, the metrics table and the overlay's labels:
// under a decimal-comma locale printf's %g and std::to_string wrote "0,25", so a message
// no longer read as tools/python's (which ignores the locale), and an overlay drawn in an
// application differed from the same one drawn by `scalehp`.
TEST(Locale, TheEnginesTextIsTheCLocalesUnderADecimalCommaLocale) {
  const std::string models = std::string(SCALEHP_SOURCE_DIR) + "/models/";
  if (!std::ifstream(models + "scalehp-small.safetensors")) GTEST_SKIP() << "no bundled model";
  const auto model = Model::load(models + "scalehp-small.safetensors");
  auto message = [](const auto& f) -> std::string {
    try {
      f();
    } catch (const std::exception& e) {
      return e.what();
    }
    return "(no error)";
  };
  HandResult hand;
  hand.score = 0.875f;
  hand.box = {40.5, 30.25, 150.75, 170.5};
  for (int j = 0; j < kNumJoints; ++j) hand.joints_2d[j] = {60.0 + 4.5 * j, 50.0 + 5.25 * j};
  hand.scale = 0.0123456;
  hand.root_cam = {0.01, -0.02, 0.4567};
  for (int j = 0; j < kNumJoints; ++j)
    hand.joints_cam[j] = {0.01 + 0.003 * j, -0.02 + 0.004 * j, 0.4567 + 0.001 * j};
  HandResult flat = hand;
  flat.degenerate = true;
  RgbImage image;
  image.width = 200;
  image.height = 190;
  image.rgb.assign(size_t(image.width) * image.height * 3, 90);
  MetricAccumulator acc;
  Joints3d gt, pred;
  for (int j = 0; j < kNumJoints; ++j) {
    gt.row(j) << 0.01 * j, -0.015 * j, 0.5 + 0.002 * j;
    pred.row(j) << 0.011 * j + 0.0013, -0.014 * j, 0.52 + 0.0021 * j;
  }
  acc.add_pose(gt, pred);
  acc.add_scale(0.0105, 0.0123);
  acc.add_projection({600.5, 600.5, 320.25, 240.75}, gt, pred);
  acc.add_detections({{10.5, 20.5, 60.5, 90.5}}, {{11.5, 21.5, 61.5, 91.5}});
  auto texts = [&] {
    EngineOptions threshold;
    threshold.box_threshold = 1.5;
    threshold.backend = "cpu";
    Attrs a;
    a.set("scale", 0.17677669529663687).set("eps", 1e-05);
    return std::vector<std::string>{
        a.to_string(),
        message([&] {
          check_intrinsics(Intrinsics<double>{12.5, 12.5, 320, 240}, 640, 480, "K");
        }),
        message([&] {
          check_intrinsics(Intrinsics<double>{200, 1000.5, 320, 240}, 640, 480, "K");
        }),
        message([&] {
          check_intrinsics(Intrinsics<double>{600, 600, 2000.5, -0.75}, 640, 480, "K");
        }),
        message([&] {
          check_intrinsics(Intrinsics<float>{-1.5f, 600.25f, 320, 240});
        }),
        message([&] { Engine(model, threshold); }),
        summary_table(acc.summary()),
        format_general(0.25) + " " + format_fixed(-2.5, 3) + " " + format_shortest(0.1)};
  };
  auto pictures = [&] {
    return std::vector<std::vector<uint8_t>>{encode_png(draw_overlay(image, {hand, flat})),
                                             encode_png(draw_metric_views({hand}))};
  };
  const std::vector<std::string> c_texts = texts();
  const std::vector<std::vector<uint8_t>> c_pictures = pictures();
  std::vector<std::string> here_texts;
  std::vector<std::vector<uint8_t>> here_pictures;
  std::string shown;
  if (!in_comma_locale(
          [&] {
            here_texts = texts();
            here_pictures = pictures();
          },
          &shown))
    GTEST_SKIP() << kNoLocale;
  ASSERT_EQ(shown, "0,25") << "the locale does not print a decimal comma";
  ASSERT_EQ(here_texts.size(), c_texts.size());
  for (size_t i = 0; i < c_texts.size(); ++i) EXPECT_EQ(here_texts[i], c_texts[i]) << i;
  // What they say, in the "C" locale's printf terms (std::to_string for the solver's K).
  EXPECT_EQ(c_texts[0], "eps=1e-05 scale=0.17677669529663687");
  EXPECT_NE(
      c_texts[1].find("focal length fx = 12.5 px is absurd for a 640x480 image: it must lie between 0.05 "
                      "and 100 times the long edge (a field of view of 169 to 0.57 degrees)"),
      std::string::npos)
      << c_texts[1];
  EXPECT_NE(c_texts[2].find("pixel aspect fx/fy = 0.1999 is absurd (it must lie between 1/4 and 4)"),
            std::string::npos)
      << c_texts[2];
  EXPECT_NE(c_texts[3].find("principal point (2000.5, -0.75) lies far outside the 640x480 image"),
            std::string::npos)
      << c_texts[3];
  EXPECT_EQ(c_texts[4], "focal lengths must be positive and finite (fx = -1.500000, fy = 600.250000)");
  EXPECT_NE(c_texts[5].find("got 1.5"), std::string::npos) << c_texts[5];
  EXPECT_NE(c_texts[6].find("CS-MPJPE                       "), std::string::npos) << c_texts[6];
  EXPECT_EQ(c_texts[7], "0.25 -2.500 0.1");
  ASSERT_EQ(here_pictures.size(), c_pictures.size());
  for (size_t i = 0; i < c_pictures.size(); ++i) EXPECT_TRUE(here_pictures[i] == c_pictures[i]) << i;
}

}  // namespace
}  // namespace scalehp
