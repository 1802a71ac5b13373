// `scalehp eval --model --data`, `scalehp parity` and `scalehp bench --image`
// on the tiny golden model, run as a user runs them.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <set>
#include <sstream>
#include <string>
#include <utility>

#include "cli_fixture.h"
#include "model_fixtures.h"
#include "npy.h"

namespace {

namespace fs = std::filesystem;

const std::string kGolden = std::string(SCALEHP_TEST_DATA) + "/golden/tiny/";
const std::string kModel = kGolden + "model.safetensors";
// For the tests that need plausible solves, which the tiny random-weight model does not give.
const std::string kBundled = std::string(SCALEHP_SOURCE_DIR) + "/models/scalehp-small.safetensors";
const std::string kSample = std::string(SCALEHP_SOURCE_DIR) + "/models/samples/two_hands.jpg";

using scalehp::HostTensor;
using scalehp::read_npy;
using scalehp::write_npy;
using scalehp::test::CliRun;
using scalehp::test::slurp;

class ModelCommands : public scalehp::test::CliTest {};

// A one-image dataset whose ground truth is the engine's own answer for the
// hand it solves: every error is 0 and the hand is found; the hands whose
// solve is degenerate are left out of the ground truth.
TEST_F(ModelCommands, EvalOfTheModelsOwnAnswersIsExact) {
  const fs::path data = dir_ / "set";
  fs::create_directories(data / "rgb");
  // The bundled model on its sample: the tiny random model's solves on its image are
  // degenerate or no hand at all, which a ground truth may not hold.
  const std::string img = (data / "rgb" / "00000000.jpg").string();
  fs::copy_file(kSample, img);
  const nlohmann::json K = {{408.0603, 0, 269.9066}, {0, 416.1958, 205.2437}, {0, 0, 1}};
  std::ofstream(data / "K.json") << nlohmann::json::array({K}).dump();
  const CliRun inf = run("infer '" + img + "' --model '" + kBundled + "' --K-json '" +
                         (data / "K.json").string() + "' --backend cpu --json");
  ASSERT_EQ(inf.rc, 0) << inf.err;
  nlohmann::json hands = nlohmann::json::array();
  size_t implausible = 0;
  for (const auto& h : nlohmann::json::parse(inf.out)["images"].empty() ? nlohmann::json::parse(inf.out)["hands"]
                                                                        : nlohmann::json())
    if (!h["degenerate"].get<bool>()) {
      hands.push_back({{"xyz", h["joints_cam"]}, {"uv", h["joints_2d"]}, {"box", h["box"]}});
      implausible += h["joints_behind_camera"].get<int>() > 0 ? 1 : 0;
    }
  ASSERT_GE(hands.size(), 1u);
  std::ofstream(data / "hands.json") << nlohmann::json::array({hands}).dump();
  const CliRun ev =
      run("eval --model '" + kBundled + "' --data '" + data.string() + "' --backend cpu --json");
  ASSERT_EQ(ev.rc, 0) << ev.err;
  const nlohmann::json j = nlohmann::json::parse(ev.out);
  EXPECT_EQ(j["count"].get<size_t>(), hands.size());
  EXPECT_DOUBLE_EQ(j["det_recall"].get<double>(), 1.0);
  // Up to the JSON round trip and the metrics' own arithmetic: well under a micrometre.
  for (const char* k : {"cs_mpjpe_mm", "r_mpjpe_mm", "pa_mpjpe_mm", "root_l2_mm"})
    EXPECT_LT(std::abs(j[k].get<double>()), 1e-3) << k;
  EXPECT_LT(j["j2d_px"].get<double>(), 1e-4);
  // Each hand is matched to its own answer: none degenerate, and the implausible ones counted.
  EXPECT_EQ(j["degenerate_hands"].get<size_t>(), 0u);
  EXPECT_EQ(j["implausible_hands"].get<size_t>(), implausible);
  // The scale error is |s - s*(joints_cam)|: the model's J_rel is not exactly
  // IMR-normalized, so it is not 0, but it must be a finite number of millimetres.
  EXPECT_TRUE(std::isfinite(j["scale_l1_mm"].get<double>()));
  // Recall by COCO box-area class: 1 for every class that has hands, null for the others.
  auto size_class = [](const nlohmann::json& b) {
    const double area = (b[2].get<double>() - b[0].get<double>()) * (b[3].get<double>() - b[1].get<double>());
    return area < 32 * 32 ? "small" : area < 96 * 96 ? "medium" : "large";
  };
  std::multiset<std::string> present;
  for (const auto& h : hands) present.insert(size_class(h["box"]));
  for (const char* c : {"small", "medium", "large"}) {
    const nlohmann::json& r = j[std::string("det_recall_") + c];
    if (present.count(c)) EXPECT_DOUBLE_EQ(r.get<double>(), 1.0) << c;
    else EXPECT_TRUE(r.is_null()) << c;
  }
  // A large hand mostly outside the image that nothing can match: missed, in its class (one
  // wholly outside is refused: no detector can find it).
  hands.push_back({{"xyz", hands[0]["xyz"]}, {"uv", hands[0]["uv"]}, {"box", {480, 380, 760, 660}}});
  std::ofstream(data / "hands.json") << nlohmann::json::array({hands}).dump();
  const CliRun miss =
      run("eval --model '" + kBundled + "' --data '" + data.string() + "' --backend cpu --json");
  ASSERT_EQ(miss.rc, 0) << miss.err;
  const nlohmann::json m = nlohmann::json::parse(miss.out);
  EXPECT_DOUBLE_EQ(m["det_recall"].get<double>(), double(hands.size() - 1) / double(hands.size()));
  const double large = double(present.count("large"));
  EXPECT_DOUBLE_EQ(m["det_recall_large"].get<double>(), large / (large + 1));
  // Without --model, eval takes $SCALEHP_MODEL (else the bundled model), as infer does.
  const CliRun env =
      run("eval --data '" + data.string() + "' --backend cpu --json", "SCALEHP_MODEL='" + kBundled + "'");
  ASSERT_EQ(env.rc, 0) << env.err;
  EXPECT_EQ(nlohmann::json::parse(env.out), m);
  // A $SCALEHP_MODEL that is not there is the user's file, not "the bundled model".
  const std::string gone = (dir_ / "gone.safetensors").string();
  const CliRun missing =
      run("eval --data '" + data.string() + "' --backend cpu", "SCALEHP_MODEL='" + gone + "'");
  EXPECT_EQ(missing.rc, 2);
  EXPECT_NE(
      missing.err.find("SCALEHP_MODEL=" + gone + ": cannot open the model file: No such file or directory"),
      std::string::npos)
      << missing.err;
  EXPECT_EQ(missing.err.find("bundled model " + gone), std::string::npos) << missing.err;
  // One that is there but no model says where it came from as well ("/tmp: is a directory").
  for (const auto& [bad, why] : {std::pair{dir_.string(), ": is a directory, not a model file"},
                                 std::pair{data.string() + "/K.json", ": corrupt or truncated model file"}}) {
    const CliRun r = run("eval --data '" + data.string() + "' --backend cpu", "SCALEHP_MODEL='" + bad + "'");
    EXPECT_EQ(r.rc, 2) << r.err;
    EXPECT_EQ(r.err.rfind("scalehp eval: SCALEHP_MODEL=" + bad + why, 0), 0u) << r.err;
  }
  // Bad datasets are input errors.
  EXPECT_EQ(run("eval --model '" + kModel + "' --data '" + (dir_ / "nothing").string() + "'").rc, 2);
  const CliRun no_data = run("eval --model '" + kModel + "'");
  EXPECT_EQ(no_data.rc, 2);
  EXPECT_NE(no_data.err.find("needs --data DIR"), std::string::npos) << no_data.err;
}

// A --data that is no directory, or one that cannot be read, is said to be so
// (it was "no K.json", or a filesystem error with exit 1), and so is an image
// that cannot be read, with the system's reason.
TEST_F(ModelCommands, EvalSaysWhatIsWrongWithTheDataDirectory) {
  const auto refused = [&](const fs::path& data, const std::string& what, const std::string& as = "") {
    const CliRun r = run("eval --model '" + kModel + "' --data '" + data.string() + "' --backend cpu", as);
    EXPECT_EQ(r.rc, 2) << r.err;
    EXPECT_NE(r.err.find(what), std::string::npos) << "'" << what << "' not in: " << r.err;
  };
  refused(dir_ / "nothing", (dir_ / "nothing").string() + ": no such directory");
  std::ofstream(dir_ / "file") << "{}";
  refused(dir_ / "file", (dir_ / "file").string() + ": not a directory (a dataset is a folder)");
  std::string as;
  if (!unprivileged(&as, {kModel})) GTEST_SKIP() << "root, and nobody cannot run the tool";
  const fs::path data = dir_ / "d";  // one image, no hands
  fs::create_directories(data / "rgb");
  ASSERT_TRUE(cv::imwrite((data / "rgb" / "00000000.jpg").string(), cv::imread(kGolden + "image.png")));
  std::ofstream(data / "K.json") << "[[[129.8, 0, 58.5], [0, 129.8, 37], [0, 0, 1]]]";
  std::ofstream(data / "hands.json") << "[[]]";
  fs::permissions(data, fs::perms::none);
  refused(data, data.string() + ": cannot read the directory: Permission denied", as);
  fs::permissions(data, fs::perms::owner_all | fs::perms::group_read | fs::perms::group_exec |
                            fs::perms::others_read | fs::perms::others_exec);
  fs::permissions(data / "rgb" / "00000000.jpg", fs::perms::none);
  refused(data, "00000000.jpg: cannot open the image file: Permission denied", as);
}

// Images without ground-truth hands: recall, the errors, their AUCs and PCK
// curves are undefined, null in the JSON and n/a in the table (recall was 0
// and the AUCs 0); a dataset without images is an input error.
TEST_F(ModelCommands, EvalWithoutHandsIsUndefinedNotZero) {
  const fs::path data = dir_ / "empty";
  fs::create_directories(data / "rgb");
  ASSERT_TRUE(cv::imwrite((data / "rgb" / "00000000.jpg").string(), cv::imread(kGolden + "image.png")));
  const nlohmann::json K = {{129.8, 0, 58.5}, {0, 129.8, 37}, {0, 0, 1}};
  std::ofstream(data / "K.json") << nlohmann::json::array({K}).dump();
  std::ofstream(data / "hands.json") << "[[]]";
  const std::string eval = "eval --model '" + kModel + "' --data '" + data.string() + "' --backend cpu";
  const CliRun js = run(eval + " --json");
  ASSERT_EQ(js.rc, 0) << js.err;
  const nlohmann::json j = nlohmann::json::parse(js.out);
  EXPECT_EQ(j["gt_hands"].get<int>(), 0);
  for (const char* k : {"det_recall", "cs_mpjpe_mm", "pa_mpjpe_mm", "root_l2_mm", "auc_0_50mm", "pa_auc_0_50mm",
                        "pck_cs", "scale_l1_mm", "j2d_px"})
    EXPECT_TRUE(j[k].is_null()) << k << " = " << j[k];
  // The prediction files' form's counts of 2D samples and boxes, which this form does not
  // fill (it gives j2d_px and det_recall): they read 0 beside real figures.
  for (const char* k : {"count_2d", "skipped_2d", "gt_boxes", "err_2d_px", "detection_recall_iou50"})
    EXPECT_FALSE(j.contains(k)) << k;
  const CliRun text = run(eval);
  ASSERT_EQ(text.rc, 0) << text.err;
  EXPECT_NE(text.out.find("det_recall n/a (0 of 0 hands"), std::string::npos) << text.out;
  EXPECT_NE(text.out.find("scale L1                          n/a"), std::string::npos) << text.out;
  EXPECT_EQ(text.out.find(" 0.000"), std::string::npos) << text.out;
  std::ofstream(data / "K.json") << "[]";
  std::ofstream(data / "hands.json") << "[]";
  const CliRun none = run(eval);
  EXPECT_EQ(none.rc, 2);
  EXPECT_NE(none.err.find("no images to evaluate"), std::string::npos) << none.err;
}

// A dataset whose ground truth cannot be in metres in the camera frame, or whose intrinsics do not
// fit its image, is refused, naming the file, the entry and the image, not measured.
TEST_F(ModelCommands, EvalRefusesGroundTruthBehindTheCameraAndAbsurdIntrinsics) {
  const fs::path data = dir_ / "bad_gt";
  fs::create_directories(data / "rgb");
  ASSERT_TRUE(cv::imwrite((data / "rgb" / "00000000.jpg").string(), cv::imread(kGolden + "image.png")));
  nlohmann::json hand = {{"uv", nlohmann::json::array()}, {"box", {10, 10, 60, 60}}};
  for (int j = 0; j < 21; ++j) {
    hand["xyz"].push_back({0.01 * j, 0.02, 0.4});
    hand["uv"].push_back({50.0, 30.0});
  }
  hand["xyz"][7][2] = -0.25;  // joint 7 behind the camera
  std::ofstream(data / "hands.json") << nlohmann::json::array({nlohmann::json::array({hand})}).dump();
  const nlohmann::json K = {{129.8, 0, 58.5}, {0, 129.8, 37}, {0, 0, 1}};
  std::ofstream(data / "K.json") << nlohmann::json::array({K}).dump();
  const std::string eval = "eval --model '" + kModel + "' --data '" + data.string() + "' --backend cpu";
  const CliRun behind = run(eval);
  EXPECT_EQ(behind.rc, 2);
  EXPECT_NE(behind.err.find("hands.json: [0][0].xyz[7]: z = -0.25 m puts a ground-truth joint behind the camera"),
            std::string::npos)
      << behind.err;

  // A hand in millimetres: every metric would be a thousand times too large.
  for (auto& joint : hand["xyz"])
    for (auto& v : joint) v = v.get<double>() * 1000;
  hand["xyz"][7][2] = 400.0;
  std::ofstream(data / "hands.json") << nlohmann::json::array({nlohmann::json::array({hand})}).dump();
  const CliRun mm = run(eval);
  EXPECT_EQ(mm.rc, 2);
  EXPECT_NE(mm.err.find("hands.json: [0][0].xyz: a hand whose IMR bones average 30 m is no hand: joints are "
                        "metres in the camera frame (millimetres?)"),
            std::string::npos)
      << mm.err;

  for (auto& joint : hand["xyz"])
    for (auto& v : joint) v = v.get<double>() / 1000;
  std::ofstream(data / "hands.json") << nlohmann::json::array({nlohmann::json::array({hand})}).dump();
  const nlohmann::json far = {{1e6, 0, 58.5}, {0, 1e6, 37}, {0, 0, 1}};  // a focal length for another image
  std::ofstream(data / "K.json") << nlohmann::json::array({far}).dump();
  const CliRun absurd = run(eval);
  EXPECT_EQ(absurd.rc, 2);
  EXPECT_NE(absurd.err.find("K.json [0] (rgb/00000000.jpg): focal length fx = 1e+06 px is absurd"), std::string::npos)
      << absurd.err;
  EXPECT_EQ(absurd.err.find("--K"), std::string::npos) << absurd.err;  // no --K was given
}

// A model whose arithmetic overflows on the image: eval and infer stop with
// the image and the stage output that shows it, not a table of NaN or no hands.
TEST_F(ModelCommands, ModelThatOverflowsNamesTheImageAndTheTensor) {
  const fs::path data = dir_ / "overflow";
  fs::create_directories(data / "rgb");
  ASSERT_TRUE(cv::imwrite((data / "rgb" / "00000000.jpg").string(), cv::imread(kGolden + "image.png")));
  std::ofstream(data / "hands.json") << "[[]]";
  std::ofstream(data / "K.json") << nlohmann::json::array({{{129.8, 0, 58.5}, {0, 129.8, 37}, {0, 0, 1}}}).dump();
  const fs::path model = dir_ / "overflow.safetensors";
  const std::vector<uint8_t> bytes = scalehp::testing::model_that_overflows(kModel);
  std::ofstream(model, std::ios::binary).write(reinterpret_cast<const char*>(bytes.data()), long(bytes.size()));
  const std::string tail = ": the model's enc_layer0_memory holds NaN at flat index 0";
  const CliRun eval = run("eval --model '" + model.string() + "' --data '" + data.string() + "' --backend cpu");
  EXPECT_EQ(eval.rc, 2);
  EXPECT_NE(eval.err.find((data / "rgb" / "00000000.jpg").string() + tail), std::string::npos) << eval.err;
  const CliRun infer = run("infer '" + (data / "rgb" / "00000000.jpg").string() + "' --K 129.8,129.8,58.5,37 --model '" +
                           model.string() + "' --backend cpu");
  EXPECT_EQ(infer.rc, 2);
  EXPECT_NE(infer.err.find((data / "rgb" / "00000000.jpg").string() + tail), std::string::npos) << infer.err;
  // parity compares the NaN instead of stopping at it, and names where it starts
  const CliRun parity = run("parity --image '" + (data / "rgb" / "00000000.jpg").string() + "' --model '" +
                            model.string() + "'");
  EXPECT_EQ(parity.rc, 1) << parity.err;
  EXPECT_NE(parity.out.find("backbone_out0"), std::string::npos) << parity.out;
  EXPECT_NE(parity.out.find("NaN from enc_src on"), std::string::npos) << parity.out;
  EXPECT_NE(parity.out.find("parity: bounds exceeded"), std::string::npos) << parity.out;
}

// --oracle-boxes and --gt-parts on a ground truth that is the engine's own
// answer moved by a known offset (25.1 cm, re-projected for the 2D joints):
// the oracle box (the hand's own box) takes the same query, so CS-MPJPE is
// the offset; with every part from the ground truth the solve is exact.
TEST_F(ModelCommands, OracleBoxesAndGroundTruthParts) {
  const fs::path data = dir_ / "shifted";
  fs::create_directories(data / "rgb");
  const std::string img = (data / "rgb" / "00000000.jpg").string();
  fs::copy_file(kSample, img);  // the bundled model's sample, as in EvalOfTheModelsOwnAnswersIsExact
  const double fx = 408.0603, cx = 269.9066, cy = 205.2437;
  const nlohmann::json K = {{fx, 0, cx}, {0, fx, cy}, {0, 0, 1}};
  std::ofstream(data / "K.json") << nlohmann::json::array({K}).dump();
  const CliRun inf = run("infer '" + img + "' --model '" + kBundled + "' --K-json '" +
                         (data / "K.json").string() + "' --backend cpu --json");
  ASSERT_EQ(inf.rc, 0) << inf.err;
  const double shift[3] = {0.02, -0.01, 0.25};
  nlohmann::json hands = nlohmann::json::array();
  const nlohmann::json answer = nlohmann::json::parse(inf.out);
  for (const auto& h : answer["hands"]) {
    if (h["degenerate"].get<bool>()) continue;
    nlohmann::json xyz = nlohmann::json::array(), uv = nlohmann::json::array();
    for (const auto& j : h["joints_cam"]) {
      const double x = j[0].get<double>() + shift[0], y = j[1].get<double>() + shift[1], z = j[2].get<double>() + shift[2];
      xyz.push_back({x, y, z});
      uv.push_back({fx * x / z + cx, fx * y / z + cy});
    }
    hands.push_back({{"xyz", xyz}, {"uv", uv}, {"box", h["box"]}});
  }
  ASSERT_GE(hands.size(), 1u);
  std::ofstream(data / "hands.json") << nlohmann::json::array({hands}).dump();
  auto eval = [&](const std::string& extra) {
    const CliRun ev =
        run("eval --model '" + kBundled + "' --data '" + data.string() + "' --backend cpu --json " + extra);
    EXPECT_EQ(ev.rc, 0) << extra << ": " << ev.err;
    return ev.rc == 0 ? nlohmann::json::parse(ev.out) : nlohmann::json::object();
  };
  const double offset_mm = 1000 * std::sqrt(shift[0] * shift[0] + shift[1] * shift[1] + shift[2] * shift[2]);
  const nlohmann::json orc = eval("--oracle-boxes");
  ASSERT_FALSE(orc.empty());
  EXPECT_EQ(orc["count"].get<size_t>(), hands.size());
  EXPECT_DOUBLE_EQ(orc["det_recall"].get<double>(), 1.0);
  EXPECT_NEAR(orc["cs_mpjpe_mm"].get<double>(), offset_mm, 1e-3);
  EXPECT_LT(orc["pa_mpjpe_mm"].get<double>(), 1.0);  // the same pose, seen from a little further off
  const nlohmann::json all = eval("--oracle-boxes --gt-parts 2d,3d,scale");
  ASSERT_FALSE(all.empty());
  for (const char* k : {"cs_mpjpe_mm", "pa_mpjpe_mm", "root_l2_mm", "j2d_px", "scale_l1_mm"})
    EXPECT_LT(std::abs(all[k].get<double>()), 1e-3) << k;
  // The model's own 2D joints with the true shape and scale: the solve puts the
  // hand back where the model saw it, far from the moved ground truth.
  const nlohmann::json shape = eval("--oracle-boxes --gt-parts 3d,scale");
  ASSERT_FALSE(shape.empty());
  EXPECT_GT(shape["cs_mpjpe_mm"].get<double>(), 100.0);
  EXPECT_LT(std::abs(shape["scale_l1_mm"].get<double>()), 1e-6);
  // Without --oracle-boxes the parts apply to the detected hands that match.
  const nlohmann::json det = eval("--gt-parts 2d,3d,scale");
  ASSERT_FALSE(det.empty());
  EXPECT_EQ(det["count"].get<size_t>(), hands.size());
  EXPECT_LT(std::abs(det["cs_mpjpe_mm"].get<double>()), 1e-3);
  const CliRun bad = run("eval --model '" + kModel + "' --data '" + data.string() + "' --gt-parts 2d,pose");
  EXPECT_EQ(bad.rc, 2);
  EXPECT_NE(bad.err.find("unknown part 'pose'"), std::string::npos) << bad.err;
  for (const char* parts : {",", "2d,", "2d,,3d"}) {  // was taken as no part, or as 2d, 3d
    const CliRun empty =
        run("eval --model '" + kModel + "' --data '" + data.string() + "' --gt-parts " + parts);
    EXPECT_EQ(empty.rc, 2) << parts;
    EXPECT_EQ(empty.err, "scalehp eval: --gt-parts: an empty part in '" + std::string(parts) +
                             "' (choose from 2d, 3d, scale)\n")
        << parts;
  }
}

TEST_F(ModelCommands, ParityOfVulkanAndCpuIsWithinBounds) {
  const CliRun r = run("parity --model '" + kModel + "' --image '" + kGolden + "image.png' --K 129.8,129.8,58.5,37");
  ASSERT_EQ(r.rc, 0) << r.out << r.err;
  EXPECT_NE(r.out.find("hand_j2d"), std::string::npos);
  EXPECT_NE(r.out.find("parity: ok"), std::string::npos);
  // The Vulkan run took the CPU's selections; its own are compared as well.
  EXPECT_NE(r.out.find("vulkan own_topk_indices"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("vulkan own_kept_indices"), std::string::npos) << r.out;
  // An impossible bound is reported as exceeded with a non-zero exit.
  const CliRun tight =
      run("parity --model '" + kModel + "' --image '" + kGolden + "image.png' --K 129.8,129.8,58.5,37 --bound 1e-12");
  EXPECT_EQ(tight.rc, 1) << tight.out;
  EXPECT_NE(tight.out.find("EXCEEDED"), std::string::npos);
}

// parity --golden: each backend against the Python reference's tensors, the
// model, image and intrinsics taken from the golden directory. A golden tensor
// that is off shows as the largest difference of both backends, and a golden
// selection that differs stops the comparison with the reference there.
TEST_F(ModelCommands, ParityComparesBothBackendsWithAGoldenDirectory) {
  const CliRun r = run("parity --golden '" + kGolden + "'");
  ASSERT_EQ(r.rc, 0) << r.out << r.err;
  EXPECT_NE(r.out.find("cpu-golden  vulkan-golden"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("parity: ok"), std::string::npos);
  const auto summary = [](const std::string& out) {
    const size_t at = out.find("golden (");
    return at == std::string::npos ? std::string() : out.substr(at, out.find('\n', at) - at);
  };
  const auto largest = [](const std::string& line, const std::string& backend) {
    const size_t at = line.find(": largest relative difference");
    const size_t b = line.find(" " + backend + " ", at);
    return b == std::string::npos ? INFINITY : std::atof(line.c_str() + b + backend.size() + 2);
  };
  const std::string line = summary(r.out);
  EXPECT_NE(line.find("float32"), std::string::npos) << line;
  EXPECT_LT(largest(line, "cpu"), 1e-4) << line;
  EXPECT_LT(largest(line, "vulkan"), 1e-4) << line;
  EXPECT_EQ(r.out.find("not compared"), std::string::npos) << r.out;

  const std::filesystem::path g = dir_ / "golden";
  std::filesystem::copy(kGolden, g);
  HostTensor text = read_npy((g / "enc_layer0_text.npy").string());
  for (int64_t i = 0; i < text.numel(); ++i) text.f32()[i] *= 1.01f;
  write_npy((g / "enc_layer0_text.npy").string(), text);
  const CliRun off = run("parity --golden '" + g.string() + "'");
  ASSERT_EQ(off.rc, 0) << off.out << off.err;  // the verdict is Vulkan against the CPU's
  const std::string off_line = summary(off.out);
  EXPECT_NE(off_line.find("(enc_layer0_text), vulkan"), std::string::npos) << off_line;
  EXPECT_GT(largest(off_line, "cpu"), 5e-3) << off_line;
  EXPECT_GT(largest(off_line, "vulkan"), 5e-3) << off_line;

  HostTensor topk = read_npy((g / "topk_indices.npy").string());
  ASSERT_GE(topk.numel(), 2);
  std::swap(topk.i32()[0], topk.i32()[1]);
  write_npy((g / "topk_indices.npy").string(), topk);
  const CliRun sel = run("parity --golden '" + g.string() + "'");
  ASSERT_EQ(sel.rc, 0) << sel.out << sel.err;
  EXPECT_NE(sel.out.find("2 of the reference's " + std::to_string(topk.numel()) + " differ from the cpu's"),
            std::string::npos)
      << sel.out;
  EXPECT_NE(sel.out.find("golden: topk_indices differs from the reference's"), std::string::npos) << sel.out;

  const CliRun missing = run("parity --golden '" + path("none") + "'");
  EXPECT_EQ(missing.rc, 2);
  EXPECT_NE(missing.err.find("golden.json: cannot open"), std::string::npos) << missing.err;
  std::ofstream(path("bad.json")) << "{\"K\": 3}";
  std::filesystem::create_directories(dir_ / "bad");
  std::filesystem::rename(path("bad.json"), dir_ / "bad" / "golden.json");
  const CliRun bad = run("parity --golden '" + (dir_ / "bad").string() + "'");
  EXPECT_EQ(bad.rc, 2);
  EXPECT_NE(bad.err.find("not a golden index"), std::string::npos) << bad.err;
}

// The golden tensors are of the directory's image, K and model: another --image compared both
// backends with another input's tensors (every row a large difference, no word why), a golden
// tensor of another shape showed as inf, and a golden.json without K said nlohmann's
// "[json.exception.out_of_range.403] key 'K' not found".
TEST_F(ModelCommands, ParityRefusesAGoldenDirectorysTensorsForAnotherInput) {
  const std::filesystem::path g = dir_ / "golden";
  std::filesystem::copy(kGolden, g);
  const std::string golden = "parity --golden '" + g.string() + "'";
  // The same inputs named again are taken.
  const CliRun same = run(golden + " --image '" + (g / "image.png").string() + "' --model '" + kModel + "'");
  EXPECT_EQ(same.rc, 0) << same.err;
  cv::Mat other = cv::imread((g / "image.png").string());
  other.at<cv::Vec3b>(0, 0)[0] ^= 1;
  ASSERT_TRUE(cv::imwrite(path("other.png"), other));
  std::string weights = slurp(kModel);
  weights.back() ^= 1;  // the last byte of the last tensor: another model that loads
  std::ofstream(path("other.safetensors"), std::ios::binary) << weights;
  const std::string tail = " that --golden " + g.string() + " holds: its tensors are of that one (leave ";
  for (const auto& [args, said] : std::vector<std::pair<std::string, std::string>>{
           {" --image '" + path("other.png") + "'", "--image " + path("other.png") +
                                                        " is another image than the " + g.string() +
                                                        "/image.png" + tail + "--image out)"},
           {" --K 130,130,58.5,37", "--K gives other intrinsics than the K" + tail + "--K out)"},
           {" --model '" + path("other.safetensors") + "'", "--model " + path("other.safetensors") +
                                                                " is another model than the " + g.string() +
                                                                "/model.safetensors" + tail + "--model out)"},
       }) {
    const CliRun r = run(golden + args);
    EXPECT_EQ(r.rc, 2) << args;
    EXPECT_EQ(r.err, "scalehp parity: " + said + "\n") << args;
  }
  HostTensor text = read_npy((g / "enc_layer0_text.npy").string());
  text.shape = {text.numel() / 2};
  text.bytes.resize(text.bytes.size() / 2);
  write_npy((g / "enc_layer0_text.npy").string(), text);
  const CliRun shape = run(golden);
  ASSERT_EQ(text.shape, scalehp::Shape{64});  // of [4, 32]; read back as one row of 64
  EXPECT_NE(shape.out.find("the reference's is [1,64], the backends' [4,32]"), std::string::npos)
      << shape.out;
  // said in the summary too, where it gave the largest difference as inf
  EXPECT_NE(shape.out.find("golden: 1 tensor of another shape than the reference's, not compared "
                           "(enc_layer0_text first)\n"),
            std::string::npos)
      << shape.out;
  EXPECT_EQ(shape.out.find(" inf "), std::string::npos) << shape.out;
  // DIR's own model file replaced by another architecture's (the bundled model): every row
  // compared two models' tensors, with a summary of inf and exit 0.
  std::filesystem::copy_file(kBundled, g / "model.safetensors",
                             std::filesystem::copy_options::overwrite_existing);
  const CliRun swapped = run(golden);
  EXPECT_EQ(swapped.rc, 2) << swapped.out;
  EXPECT_EQ(swapped.err,
            "scalehp parity: " + g.string() + "/model.safetensors: its configuration is not the one " +
                g.string() +
                "/golden.json records (backbone.depths [1,1,1,1], not [1,1,2,1]): the "
                "golden tensors are another model's (`ref.py golden --model FILE --out DIR` writes "
                "them for this one)\n");
  std::ofstream((g / "golden.json").string()) << "{\"config\": {}}";
  const CliRun bad = run(golden);
  EXPECT_EQ(bad.rc, 2);
  EXPECT_EQ(bad.err,
            "scalehp parity: " + g.string() + "/golden.json: not a golden index: key 'K' not found\n");
}

// parity and bench take --K-json like infer: the same matrix as a file gives
// the same table as --K; two matrices, or both options, are refused.
TEST_F(ModelCommands, ParityAndBenchTakeTheIntrinsicsAsJson) {
  const std::string img = "--model '" + kModel + "' --image '" + kGolden + "image.png'";
  std::ofstream(path("K.json")) << "[[129.8, 0, 58.5], [0, 129.8, 37], [0, 0, 1]]";
  std::ofstream(path("K2.json")) << "[[[129.8, 0, 58.5], [0, 129.8, 37], [0, 0, 1]],"
                                    " [[129.8, 0, 58.5], [0, 129.8, 37], [0, 0, 1]]]";
  const CliRun flag = run("parity " + img + " --K 129.8,129.8,58.5,37");
  const CliRun file = run("parity " + img + " --K-json '" + path("K.json") + "'");
  ASSERT_EQ(file.rc, 0) << file.out << file.err;
  EXPECT_EQ(file.out, flag.out);
  const CliRun bench =
      run("bench " + img + " --K-json '" + path("K.json") + "' --reps 1 --backends cpu --json");
  EXPECT_EQ(bench.rc, 0) << bench.err;
  const std::pair<std::string, std::string> bad[] = {
      {"parity " + img + " --K-json '" + path("K2.json") + "'",
       "holds 2 intrinsics; this command runs one image"},
      {"bench " + img + " --K 1,1,1,1 --K-json '" + path("K.json") + "'", "give --K or --K-json, not both"}};
  for (const auto& [args, msg] : bad) {
    const CliRun r = run(args);
    EXPECT_EQ(r.rc, 2) << args << "\n" << r.err;
    EXPECT_NE(r.err.find(msg), std::string::npos) << args << "\n" << r.err;
  }
}

TEST_F(ModelCommands, NumericOptionsAreCheckedAndNamed) {
  const std::string img = "--model '" + kModel + "' --image '" + kGolden + "image.png' --K 129.8,129.8,58.5,37";
  const std::string data = "--model '" + kModel + "' --data '" + dir_.string() + "'";
  const std::pair<std::string, std::string> cases[] = {
      {"eval " + data + " --limit -1", "--limit needs a whole number >= 1, got '-1'"},
      {"eval " + data + " --limit 0", "--limit needs a whole number >= 1, got '0'"},
      {"eval " + data + " --limit 2.5", "--limit needs a whole number >= 1"},
      {"eval " + data + " --box-threshold 1.5", "--box-threshold needs a score in [0, 1), got '1.5'"},
      {"eval " + data + " --box-threshold nan", "--box-threshold needs a finite number"},
      {"parity " + img + " --box-threshold x", "--box-threshold needs a finite number, got 'x'"},
      {"parity " + img + " --bound abc", "--bound needs a finite number"},
      {"bench " + img + " --reps 0", "--reps needs a whole number >= 1"},
      {"bench " + img + " --box-threshold -0.5", "--box-threshold needs a score in [0, 1)"},
      {"infer '" + kGolden + "image.png' --model '" + dir_.string() + "' --K 129.8,129.8,58.5,37 --backend cpu",
       "is a directory, not a model file"}};
  for (const auto& [args, msg] : cases) {
    const CliRun r = run(args);
    EXPECT_EQ(r.rc, 2) << args << "\n" << r.err;
    EXPECT_NE(r.err.find(msg), std::string::npos) << args << "\n" << r.err;
  }
}

TEST_F(ModelCommands, BenchReportsEveryStage) {
  const CliRun r = run("bench --model '" + kModel + "' --image '" + kGolden +
                       "image.png' --reps 2 --backends cpu,vulkan --profile 5 --json");
  ASSERT_EQ(r.rc, 0) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  for (const char* b : {"cpu", "vulkan"})
    for (const char* s : {"preprocess", "backbone", "encoder", "query_selection", "decoder", "filter", "hand_decoder",
                          "solver", "total"}) {
      ASSERT_TRUE(j[b]["median_ms"].contains(s)) << b << " " << s;
      EXPECT_GE(j[b]["median_ms"][s].get<double>(), 0) << b << " " << s;
    }
  EXPECT_GT(j["vulkan"]["info"]["weights_bytes"].get<double>(), 0);
  // Decoding the file, timed apart and the same for both backends.
  EXPECT_GT(j["cpu"]["decode_ms"].get<double>(), 0);
  EXPECT_EQ(j["cpu"]["decode_ms"], j["vulkan"]["decode_ms"]);
  // The timed engine runs without timestamp queries; a second one with them
  // splits the encoder graph, so the two parts still add up to it.
  const nlohmann::json& info = j["vulkan"]["info"];
  const double share = info["backbone_share_of_encoder_graph"].get<double>();
  EXPECT_GT(share, 0);
  EXPECT_LT(share, 1);
  EXPECT_GT(info["total_ms_with_timestamps"].get<double>(), 0);
  const nlohmann::json& med = j["vulkan"]["median_ms"];
  EXPECT_NEAR(med["backbone"].get<double>(),
              share * (med["backbone"].get<double>() + med["encoder"].get<double>()), 1e-9);
  for (const char* stage : {"encoder", "decoder"})
    EXPECT_GT(info["stage_dispatches"][stage].get<int>(), 0) << stage;
  // --profile 5, on both backends: the five costliest node patterns, costliest
  // first, layer numbers as '*'.
  for (const char* backend : {"cpu", "vulkan"}) {
    const nlohmann::json& profile = j[backend]["info"]["profile"];
    ASSERT_EQ(profile.size(), 5u) << backend << " " << j[backend]["info"].dump();
    bool pattern = false;
    for (size_t i = 0; i < profile.size(); ++i) {
      EXPECT_GE(profile[i]["dispatches"].get<int>(), 1);
      if (i) {
        EXPECT_LE(profile[i]["ms"].get<double>(), profile[i - 1]["ms"].get<double>());
      }
      const std::string node = profile[i]["node"];
      std::stringstream parts(node);
      for (std::string part; std::getline(parts, part, '.');)
        EXPECT_FALSE(!part.empty() && part.find_first_not_of("0123456789") == std::string::npos) << node;
      pattern = pattern || node.find(".*.") != std::string::npos;
    }
    EXPECT_TRUE(pattern) << backend << " " << profile.dump();
  }
}

}  // namespace
