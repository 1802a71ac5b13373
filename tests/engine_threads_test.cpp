// Engines in several threads at once, sharing one Model (README: "an Engine is for one thread
// at a time, and several may share one Model"): CPU and Vulkan engines built and run
// concurrently give, on every sample image, the bits one engine gives alone.
#include <gtest/gtest.h>

#include <atomic>
#include <cstring>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <thread>
#include <vector>

#include "error.h"
#include "golden.h"
#include "scalehp.h"

namespace scalehp {
namespace {

struct Sample {
  RgbImage image;
  Intrinsics<double> K;
};

EngineOptions on(const std::string& backend) {
  EngineOptions o;
  o.backend = backend;
  return o;
}

// Every field of every hand, to the bit.
bool same_bits(const std::vector<HandResult>& a, const std::vector<HandResult>& b, std::string* why) {
  if (a.size() != b.size()) {
    *why = std::to_string(a.size()) + " hands against " + std::to_string(b.size());
    return false;
  }
  for (size_t k = 0; k < a.size(); ++k) {
    const HandResult &x = a[k], &y = b[k];
    const bool same = x.score == y.score && x.box == y.box && x.joints_2d == y.joints_2d &&
                      x.joints_rel == y.joints_rel && x.scale == y.scale && x.root_cam == y.root_cam &&
                      x.joints_cam == y.joints_cam && x.degenerate == y.degenerate;
    if (!same) {
      *why = "hand " + std::to_string(k) + " differs (score " + std::to_string(x.score) + " against " +
             std::to_string(y.score) + ", depth " + std::to_string(x.root_cam[2]) + " against " +
             std::to_string(y.root_cam[2]) + " m)";
      return false;
    }
  }
  return true;
}

TEST(EngineThreads, EnginesInThreadsSharingOneModelGiveTheResultsOfOneAlone) {
  const std::string models = std::string(SCALEHP_SOURCE_DIR) + "/models/";
  if (!std::ifstream(models + "scalehp-small.safetensors")) GTEST_SKIP() << "no bundled model";
  std::shared_ptr<Model> model = Model::load(models + "scalehp-small.safetensors");
  std::vector<Sample> samples;
  for (const char* name : {"one_hand", "two_hands", "three_hands"}) {
    const std::string base = models + "samples/" + name;
    std::ifstream kf(base + "_K.json");
    const nlohmann::json K = nlohmann::json::parse(kf);
    samples.push_back({load_image(base + ".jpg"), {K[0][0], K[1][1], K[0][2], K[1][2]}});
  }
  const std::vector<std::string> backends = {"cpu", "vulkan"};
  // The results of one engine per backend, alone.
  std::vector<std::vector<std::vector<HandResult>>> alone(backends.size());
  for (size_t b = 0; b < backends.size(); ++b) {
    Engine engine(model, on(backends[b]));
    for (const Sample& s : samples) alone[b].push_back(engine.run(s.image, s.K));
  }
  size_t hands = 0;
  for (const auto& r : alone[0]) hands += r.size();
  ASSERT_GT(hands, 0u) << "the samples must hold hands for the comparison to mean anything";

  // Two engines per backend, each built in its own thread and run over the samples three
  // times, in an order of its own, all at once.
  constexpr int kPerBackend = 2, kRounds = 3;
  std::vector<std::string> failures(backends.size() * kPerBackend);
  std::vector<std::thread> threads;
  for (size_t b = 0; b < backends.size(); ++b)
    for (int e = 0; e < kPerBackend; ++e)
      threads.emplace_back([&, b, e] {
        std::string& failure = failures[b * kPerBackend + size_t(e)];
        try {
          Engine engine(model, on(backends[b]));
          for (int r = 0; r < kRounds; ++r)
            for (size_t i = 0; i < samples.size(); ++i) {
              const size_t s = (i + size_t(e + r)) % samples.size();
              std::string why;
              if (!same_bits(engine.run(samples[s].image, samples[s].K), alone[b][s], &why) &&
                  failure.empty())
                failure = backends[b] + " engine " + std::to_string(e) + ", round " + std::to_string(r) +
                          ", sample " + std::to_string(s) + ": " + why;
            }
        } catch (const std::exception& x) {
          failure = backends[b] + " engine " + std::to_string(e) + " threw: " + x.what();
        }
      });
  for (std::thread& t : threads) t.join();
  for (const std::string& f : failures) EXPECT_TRUE(f.empty()) << f;
}

// One Engine shared by two threads, against the rule: the call that finds it busy is
// refused with an Error that says why, and every run that goes ahead gives the bits of
// the engine alone. Thread A runs without a pause, so that B's calls nearly all find it
// busy; before the guard the two raced on the engine's graphs and results.
TEST(EngineThreads, AnEngineBusyInAnotherThreadRefusesTheCall) {
  const GoldenDir golden(std::string(SCALEHP_TEST_DATA) + "/golden/tiny");
  const Sample s{load_image(golden.image_path()), golden.K()};
  Engine engine(Model::load(golden.model_path()), on("cpu"));
  const std::vector<HandResult> alone = engine.run(s.image, s.K);
  ASSERT_FALSE(alone.empty());

  std::atomic<bool> stop{false};
  struct Tally {
    int ran = 0, refused = 0;
    std::string failure;
  };
  auto calls = [&](Tally& t, bool until_stopped) {
    // B: 200 calls, and on until one was refused (at most 20000), so that a late start of A
    // on a loaded machine cannot leave the refusal untested.
    for (int i = 0; until_stopped ? !stop.load() : i < 200 || (t.refused == 0 && i < 20000); ++i) {
      try {
        std::string why;
        const std::vector<HandResult> got = engine.run(s.image, s.K);
        ++t.ran;
        if (!same_bits(got, alone, &why) && t.failure.empty()) t.failure = "a run gave other results: " + why;
      } catch (const InputError& x) {
        if (t.failure.empty()) t.failure = std::string("InputError: ") + x.what();
      } catch (const Error& x) {
        ++t.refused;
        if (std::string(x.what()).find("one call at a time") == std::string::npos && t.failure.empty())
          t.failure = std::string("unexpected Error: ") + x.what();
      }
    }
  };
  Tally a, b;
  std::thread ta([&] { calls(a, true); });
  calls(b, false);
  stop = true;
  ta.join();
  EXPECT_TRUE(a.failure.empty()) << a.failure;
  EXPECT_TRUE(b.failure.empty()) << b.failure;
  EXPECT_GT(a.refused + b.refused, 0) << "no call found the engine busy: the test proved nothing";
  EXPECT_GT(a.ran + b.ran, 0);
  // Once both are done the engine serves calls again, and its tensors are readable.
  EXPECT_NO_THROW(engine.run(s.image, s.K));
  EXPECT_NO_THROW(engine.tensor("kept_indices"));
}

}  // namespace
}  // namespace scalehp
