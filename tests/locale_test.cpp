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
#include <locale>
#include <string>
#include <vector>

#include "op.h"
#include "scalehp.h"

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

TEST(Locale, AnEngineUnderADecimalCommaLocaleGivesTheResultsOfTheCLocale) {
  const std::string models = std::string(SCALEHP_SOURCE_DIR) + "/models/";
  if (!std::ifstream(models + "scalehp-small.safetensors")) GTEST_SKIP() << "no bundled model";
  const std::vector<HandResult> cpu = run_sample("cpu"), vulkan = run_sample("vulkan");
  const fs::path dir = fs::temp_directory_path() / ("scalehp_locale_" + std::to_string(::getpid()));
  const std::string name = comma_locale(dir);
  if (name.empty() || !std::setlocale(LC_ALL, name.c_str())) {
    fs::remove_all(dir);
    GTEST_SKIP() << "no de_DE locale to be had (the locales package and localedef)";
  }
  std::locale::global(std::locale(name));  // C++ streams too, as some applications set both
  char shown[16];
  std::snprintf(shown, sizeof shown, "%.2f", 0.25);
  const bool comma = std::string(shown) == "0,25";
  // Attributes are read in the "C" locale's terms whatever the application's.
  Attrs a{{"scale", "0.25"}, {"eps", "1e-05"}, {"comma", "0,25"}};
  EXPECT_EQ(a.f("scale"), 0.25);
  EXPECT_EQ(a.f("eps"), 1e-05);
  EXPECT_THROW(a.f("comma"), InputError);
  std::vector<HandResult> cpu_here, vulkan_here;
  std::string error;
  try {
    cpu_here = run_sample("cpu");
    vulkan_here = run_sample("vulkan");
  } catch (const std::exception& e) {
    error = e.what();
  }
  std::locale::global(std::locale::classic());
  std::setlocale(LC_ALL, "C");
  fs::remove_all(dir);
  ASSERT_TRUE(comma) << "the locale prints 0.25 as " << shown;
  ASSERT_EQ(error, "");
  ASSERT_EQ(cpu_here.size(), cpu.size());
  ASSERT_EQ(vulkan_here.size(), vulkan.size());
  for (size_t k = 0; k < cpu.size(); ++k) {
    EXPECT_EQ(cpu_here[k].joints_cam, cpu[k].joints_cam) << k;
    EXPECT_EQ(cpu_here[k].score, cpu[k].score) << k;
  }
  for (size_t k = 0; k < vulkan.size(); ++k) EXPECT_EQ(vulkan_here[k].joints_cam, vulkan[k].joints_cam) << k;
}

}  // namespace
}  // namespace scalehp
