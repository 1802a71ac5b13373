// `scalehp solve` and `scalehp eval` run as a user runs them (build/scalehp),
// on good files (compared with the library) and on bad ones (exit 2, one line
// naming the file and the problem).
#include <gtest/gtest.h>
#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <random>
#include <sstream>
#include <tuple>

#include "cli_fixture.h"
#include "hand_fixtures.h"
#include "metrics.h"
#include "solver.h"

namespace scalehp {
namespace {

namespace fs = std::filesystem;

using test::CliRun;

class CliSolveEval : public test::CliTest {
 protected:
  std::string write(const std::string& name, const std::string& text) {
    const fs::path p = dir_ / name;
    std::ofstream(p) << text;
    return p.string();
  }
  std::string write(const std::string& name, const nlohmann::json& j) { return write(name, j.dump()); }

  // A bad input: exit 2, nothing on stdout, one line that names what it must.
  void expect_rejected(const std::string& args, const std::vector<std::string>& needles) {
    const CliRun r = run(args);
    EXPECT_EQ(r.rc, 2) << args << "\n" << r.err;
    EXPECT_TRUE(r.out.empty()) << args;
    ASSERT_FALSE(r.err.empty()) << args;
    EXPECT_EQ(r.err.find('\n'), r.err.size() - 1) << "one line expected: " << r.err;
    for (const std::string& n : needles) EXPECT_NE(r.err.find(n), std::string::npos) << "'" << n << "' not in: " << r.err;
  }
};

nlohmann::json rows(const Eigen::MatrixXd& m) {
  nlohmann::json j = nlohmann::json::array();
  for (Eigen::Index r = 0; r < m.rows(); ++r) {
    nlohmann::json row = nlohmann::json::array();
    for (Eigen::Index c = 0; c < m.cols(); ++c) row.push_back(m(r, c));
    j.push_back(row);
  }
  return j;
}

Eigen::MatrixXd mat(const nlohmann::json& j) {
  Eigen::MatrixXd m(j.size(), j[0].size());
  for (std::size_t r = 0; r < j.size(); ++r)
    for (std::size_t c = 0; c < j[r].size(); ++c) m(r, c) = j[r][c].get<double>();
  return m;
}

nlohmann::json K_json(const Intrinsics<double>& K) {
  return {{K.fx, 0.0, K.cx}, {0.0, K.fy, K.cy}, {0.0, 0.0, 1.0}};
}

nlohmann::json solve_doc(std::mt19937& rng, int hands, std::vector<SolverInput<double>>* inputs,
                         Intrinsics<double>* K) {
  *K = testing::random_intrinsics(rng);
  nlohmann::json doc{{"K", K_json(*K)}, {"hands", nlohmann::json::array()}};
  for (int k = 0; k < hands; ++k) {
    testing::HandScene h = testing::random_scene(rng);
    h.K = *K;
    SolverInput<double> in{h.joints_2d(), h.joints_rel, h.scale, std::nullopt};
    nlohmann::json hand{{"joints_2d", rows(in.joints_2d)}, {"joints_rel", rows(in.joints_rel)}, {"scale", in.scale}};
    if (k == 1) {
      in.weights = JointWeights<double>::LinSpaced(0.1, 1.0);
      hand["weights"] = std::vector<double>(in.weights->data(), in.weights->data() + kNumJoints);
    }
    if (k == 2) in.joints_2d.rowwise() = in.joints_2d.row(0), hand["joints_2d"] = rows(in.joints_2d);
    inputs->push_back(in);
    doc["hands"].push_back(hand);
  }
  return doc;
}

TEST_F(CliSolveEval, SolveMatchesTheLibrary) {
  std::mt19937 rng(41);
  std::vector<SolverInput<double>> inputs;
  Intrinsics<double> K;
  const std::string file = write("hands.json", solve_doc(rng, 4, &inputs, &K));
  const CliRun r = run("solve " + file);
  ASSERT_EQ(r.rc, 0) << r.err;
  const nlohmann::json out = nlohmann::json::parse(r.out);
  ASSERT_EQ(out["hands"].size(), 4u);
  for (std::size_t k = 0; k < inputs.size(); ++k) {
    const SolverOutput<double> want = solve_hand(K, inputs[k]);
    const auto& h = out["hands"][k];
    EXPECT_EQ(h["degenerate"].get<bool>(), k == 2);
    // JSON numbers round-trip doubles exactly.
    EXPECT_EQ(mat(h["joints_cam"]), Eigen::MatrixXd(want.joints_cam));
    EXPECT_EQ(h["t_norm"].get<std::vector<double>>(), std::vector<double>(want.t_norm.data(), want.t_norm.data() + 3));
    EXPECT_EQ(h["root_cam"][2].get<double>(), want.root_cam(2));
  }
  EXPECT_EQ(out["hands"][2]["degenerate_reason"], "flat_2d");
  EXPECT_EQ(run("solve --help").rc, 0);
}

TEST_F(CliSolveEval, SolveRejectsBadFiles) {
  std::mt19937 rng(42);
  std::vector<SolverInput<double>> inputs;
  Intrinsics<double> K;
  const nlohmann::json good = solve_doc(rng, 2, &inputs, &K);

  expect_rejected("solve " + write("broken.json", std::string("{\"K\": [[1,0,0],")), {"broken.json", "malformed JSON"});
  // A byte that is not UTF-8 inside a string: the parser quotes it, the message shows \xfe.
  expect_rejected("solve " + write("utf8.json", std::string("{\"K\xfe\": 1}")), {"utf8.json", "malformed JSON", "K\\xfe"});
  expect_rejected("solve " + (dir_ / "absent.json").string(), {"absent.json", "cannot open"});
  // A key given twice was read as its last value: two "K", or two "scale" in a hand.
  std::string twice = good.dump();
  twice.insert(1, R"("K": [[300, 0, 10], [0, 300, 10], [0, 0, 1]], )");
  expect_rejected("solve " + write("twice.json", twice), {"twice.json: 'K' is given twice in one object"});
  twice = good.dump();
  twice.insert(twice.find("\"scale\""), R"("scale": 0.5, )");
  expect_rejected("solve " + write("twice2.json", twice),
                  {"twice2.json: 'scale' is given twice in one object"});
  expect_rejected("solve " + write("empty.json", std::string()), {"empty.json: the JSON file is empty"});
  // A device that never ends was read until memory ran out (every JSON reader: solve's file,
  // infer's --K-json, eval's files); the bound of every file a user names holds for JSON too.
  for (const std::string& args :
       {std::string("solve /dev/zero"),
        "infer " + write("x.png", std::string("x")) + " --K-json /dev/zero --backend cpu",
        std::string("eval --gt-xyz /dev/zero --pred-xyz /dev/zero")}) {
    const CliRun r = run(args, "timeout 60");
    EXPECT_EQ(r.rc, 2) << args << " (124: still reading)\n" << r.err;
    EXPECT_NE(r.err.find("/dev/zero: the JSON file is empty"), std::string::npos) << args << ": " << r.err;
  }
  // The parser ended its input at a NUL byte: a whole document before one ran
  // as if nothing followed it.
  expect_rejected("solve " + write("nul.json", good.dump() + std::string("\0[]", 3)),
                  {"nul.json: malformed JSON: a NUL byte at byte " + std::to_string(good.dump().size() + 1)});
  expect_rejected("solve", {"expected one argument"});
  nlohmann::json j = good;
  j["hands"][1]["joints_2d"].erase(20);
  expect_rejected("solve " + write("short.json", j), {"short.json", "hands[1].joints_2d", "expected 21 rows", "got 20"});
  j = good;
  j["hands"][0]["joints_rel"][4] = {1.0, 2.0};
  expect_rejected("solve " + write("cols.json", j), {"cols.json", "hands[0].joints_rel[4]", "expected 3 numbers"});
  j = good;
  j["hands"][0]["joints_rel"][4][1] = "x";
  expect_rejected("solve " + write("str.json", j), {"str.json", "joints_rel[4][1]", "expected a number"});
  j = good;
  j["K"][0][0] = 0.0;
  expect_rejected("solve " + write("f0.json", j), {"f0.json", "K", "focal lengths must be positive"});
  j = good;
  j["K"][1][1] = -700.0;
  expect_rejected("solve " + write("fneg.json", j), {"fneg.json", "focal lengths must be positive"});
  // 1e999 does not fit a double.
  expect_rejected("solve " + write("finf.json", std::string("{\"K\": [[1e999,0,1],[0,1,1],[0,0,1]], \"hands\": []}")),
                  {"finf.json", "malformed JSON", "overflow"});
  // NaN and Infinity, which Python's json.dump writes for floats that are not
  // finite: named, with where they are (nlohmann says "invalid literal").
  const std::string tail = " is not a JSON number (json.dump writes it for a float that is not finite)";
  const std::string nan_doc =
      "{\"K\": [[1,0,1],[0,1,1],[0,0,1]],\n \"hands\": [{\"side\": \"NaN\\\"NaN\", \"x\": NaN}]}";
  expect_rejected("solve " + write("nan.json", nan_doc),
                  {"nan.json: malformed JSON: NaN at line 2, column 38" + tail});
  expect_rejected("solve " + write("ninf.json", std::string("[\n\n  -Infinity]")),
                  {"ninf.json: malformed JSON: -Infinity at line 3, column 3" + tail});
  j = good;
  j["K"][0][1] = 0.5;
  expect_rejected("solve " + write("skew.json", j), {"skew.json", "no skew"});
  j = good;
  j.erase("K");
  expect_rejected("solve " + write("noK.json", j), {"noK.json", "missing \"K\""});
  j = good;
  j["hands"][1].erase("scale");
  expect_rejected("solve " + write("noscale.json", j), {"noscale.json", "hands[1]", "missing \"scale\""});
  j = good;
  j["hands"][0]["weights"] = std::vector<double>(20, 1.0);
  expect_rejected("solve " + write("w20.json", j), {"w20.json", "hands[0].weights", "expected 21 numbers"});
  expect_rejected("solve " + write("list.json", std::string("[1, 2]")), {"list.json", "expected an object"});
  // A misspelt optional key was passed over, the hand solved unweighted.
  j = good;
  j["hands"][1]["weight"] = std::vector<double>(21, 1.0);
  expect_rejected(
      "solve " + write("weight.json", j),
      {"weight.json: hands[1]: unknown key \"weight\" (solve reads \"joints_2d\", \"joints_rel\", "
       "\"scale\" and \"weights\" there, and ignores the other keys scalehp infer --json writes)"});
  j = good;
  j["intrinsics"] = j["K"];
  expect_rejected("solve " + write("top.json", j),
                  {"top.json: unknown key \"intrinsics\" (solve reads \"K\" and \"hands\""});
}

// Ground truth and predictions of n samples, with the library's metrics.
struct EvalFiles {
  std::vector<Joints3d> gt, pred;
  std::vector<Intrinsics<double>> K;
};

EvalFiles eval_files(std::mt19937& rng, int n) {
  EvalFiles f;
  std::normal_distribution<double> noise(0.0, 0.006);
  for (int i = 0; i < n; ++i) {
    const testing::HandScene h = testing::random_scene(rng);
    Joints3d p = h.joints_cam();
    for (int j = 0; j < kNumJoints; ++j) p.row(j) += Eigen::RowVector3d(noise(rng), noise(rng), 4 * noise(rng));
    f.gt.push_back(h.joints_cam());
    f.pred.push_back(p);
    f.K.push_back(h.K);
  }
  return f;
}

nlohmann::json list_of(const std::vector<Joints3d>& js) {
  nlohmann::json j = nlohmann::json::array();
  for (const Joints3d& x : js) j.push_back(rows(x));
  return j;
}

TEST_F(CliSolveEval, EvalMatchesTheLibrary) {
  std::mt19937 rng(43);
  const EvalFiles f = eval_files(rng, 9);
  MetricAccumulator acc;
  for (std::size_t i = 0; i < f.gt.size(); ++i) {
    acc.add_pose(f.gt[i], f.pred[i]);
    acc.add_scale(imr_scale(f.gt[i]), imr_scale(f.pred[i]));
    acc.add_projection(f.K[i], f.gt[i], f.pred[i]);
  }
  const MetricSummary want = acc.summary();
  nlohmann::json Ks = nlohmann::json::array();
  for (const auto& K : f.K) Ks.push_back(K_json(K));
  const std::string gt = write("gt_xyz.json", list_of(f.gt)), pred = write("pred_xyz.json", list_of(f.pred)),
                    k = write("gt_K.json", Ks);
  // FreiHAND's submission form [xyz_list, verts_list] gives the same numbers.
  nlohmann::json verts = nlohmann::json::array();
  for (std::size_t i = 0; i < f.gt.size(); ++i) verts.push_back(nlohmann::json::array({{0.0, 0.0, 0.5}}));
  const std::string sub = write("pred.json", nlohmann::json::array({list_of(f.pred), verts}));

  for (const std::string& p : {pred, sub}) {
    const CliRun r = run("eval --gt-xyz " + gt + " --pred-xyz " + p + " --gt-K " + k + " --json");
    ASSERT_EQ(r.rc, 0) << r.err;
    const nlohmann::json j = nlohmann::json::parse(r.out);
    EXPECT_EQ(j["count"], 9);
    EXPECT_NEAR(j["cs_mpjpe_mm"].get<double>(), want.cs_mpjpe * 1e3, 1e-9);
    EXPECT_NEAR(j["r_mpjpe_mm"].get<double>(), want.r_mpjpe * 1e3, 1e-9);
    EXPECT_NEAR(j["pa_mpjpe_mm"].get<double>(), want.pa_mpjpe * 1e3, 1e-9);
    EXPECT_NEAR(j["root_l2_mm"].get<double>(), want.root_l2 * 1e3, 1e-9);
    EXPECT_NEAR(j["root_abs_x_mm"].get<double>(), want.root_abs[0] * 1e3, 1e-9);
    EXPECT_NEAR(j["root_abs_y_mm"].get<double>(), want.root_abs[1] * 1e3, 1e-9);
    EXPECT_NEAR(j["root_abs_z_mm"].get<double>(), want.root_abs[2] * 1e3, 1e-9);
    EXPECT_NEAR(j["auc_0_50mm"].get<double>(), want.auc_cs, 1e-12);
    EXPECT_NEAR(j["scale_l1_mm"].get<double>(), want.scale_l1 * 1e3, 1e-9);
    EXPECT_NEAR(j["err_2d_px"].get<double>(), want.err_2d_px, 1e-9);
    EXPECT_GT(j["pa_mpjpe_mm"].get<double>(), 0.5);
    EXPECT_LT(j["pa_mpjpe_mm"].get<double>(), j["cs_mpjpe_mm"].get<double>());
  }
  const CliRun table = run("eval --gt-xyz " + gt + " --pred-xyz " + pred);
  ASSERT_EQ(table.rc, 0) << table.err;
  EXPECT_NE(table.out.find("CS-MPJPE"), std::string::npos);
  EXPECT_NE(table.out.find("9 samples"), std::string::npos);

  // Boxes: 2 of 3 ground-truth boxes recalled.
  const std::string gb = write("gt_boxes.json", nlohmann::json::parse("[[0,0,10,10], [[0,0,4,4],[20,20,30,30]]]"));
  const std::string pb = write("pred_boxes.json", nlohmann::json::parse("[[[1,0,10,10]], [[20,20,30,31]]]"));
  const std::string two = write("gt2.json", list_of({f.gt[0], f.gt[1]})), two_p = write("p2.json", list_of({f.pred[0], f.pred[1]}));
  const CliRun boxes = run("eval --gt-xyz " + two + " --pred-xyz " + two_p + " --gt-boxes " + gb + " --pred-boxes " + pb + " --json");
  ASSERT_EQ(boxes.rc, 0) << boxes.err;
  EXPECT_NEAR(nlohmann::json::parse(boxes.out)["detection_recall_iou50"].get<double>(), 2.0 / 3.0, 1e-15);
}

TEST_F(CliSolveEval, EvalRejectsBadFiles) {
  std::mt19937 rng(44);
  const EvalFiles f = eval_files(rng, 3);
  const std::string gt = write("gt_xyz.json", list_of(f.gt)), pred = write("pred_xyz.json", list_of(f.pred));
  const std::string two = write("pred_two.json", list_of({f.pred[0], f.pred[1]}));
  expect_rejected("eval --gt-xyz " + gt + " --pred-xyz " + two, {"pred_two.json", "has 2 samples", "gt_xyz.json", "has 3"});
  expect_rejected("eval --gt-xyz " + gt, {"--gt-xyz GT.json and --pred-xyz"});
  expect_rejected("eval --gt-xyz " + gt + " --pred-xyz " + pred + " --frobnicate", {"unknown argument '--frobnicate'"});
  // An option of the other form is named as such (it was "unknown argument").
  expect_rejected(
      "eval --gt-xyz " + gt + " --pred-xyz " + pred + " --limit 3",
      {"--limit is an option of eval --data DIR, not of eval --gt-xyz GT --pred-xyz PRED (see scalehp "
       "eval --help)"});
  expect_rejected(
      "eval --data " + dir_.string() + " --gt-xyz " + gt,
      {"--gt-xyz is an option of eval --gt-xyz GT --pred-xyz PRED, not of eval --data DIR (see scalehp "
       "eval --help)"});
  expect_rejected("eval --gt-xyz " + gt + " --pred-xyz " + write("bad.json", std::string("[[[0,0,")),
                  {"bad.json", "malformed JSON"});
  nlohmann::json p = list_of(f.pred);
  p[2][7].push_back(1.0);
  expect_rejected("eval --gt-xyz " + gt + " --pred-xyz " + write("shape.json", p), {"shape.json", "[2][7]", "expected 3 numbers, got 4"});
  p = list_of(f.pred);
  p[1].erase(0);
  expect_rejected("eval --gt-xyz " + gt + " --pred-xyz " + write("rows.json", p), {"rows.json", "[1]", "expected 21 rows"});
  // A synthetic dataset's xyz.json says null for an image without hands: said as such, with
  // what evaluates that dataset (it was "expected 21 rows of 3 numbers, got null").
  nlohmann::json with_null = list_of(f.gt);
  with_null[1] = nullptr;
  expect_rejected(
      "eval --gt-xyz " + write("xyz.json", with_null) + " --pred-xyz " + pred,
      {"xyz.json: [1]: null, an image without a hand: this list holds one hand per sample (a synthetic "
       "dataset's xyz.json has null where its hands.json has no hand, and eval --data DIR reads "
       "hands.json)"});
  // A prediction file's null is a missed hand, not the synthetic data's image without hands.
  nlohmann::json pred_null = list_of(f.pred);
  pred_null[2] = nullptr;
  expect_rejected(
      "eval --gt-xyz " + gt + " --pred-xyz " + write("pnull.json", pred_null),
      {"pnull.json: [2]: null: a prediction file holds 21x3 joints for every sample, as FreiHAND's "
       "protocol has it (a missed hand's too)"});
  // No sample gave every metric as null, exit 0; a ground-truth hand of one point made
  // PA-MPJPE divide by its size; an overflow named neither file nor sample.
  const std::string empty = write("empty.json", std::string("[]"));
  expect_rejected("eval --gt-xyz " + empty + " --pred-xyz " + empty,
                  {"empty.json: lists no sample to evaluate"});
  nlohmann::json point = list_of(f.gt);
  for (auto& joint : point[1]) joint = point[1][0];
  expect_rejected(
      "eval --gt-xyz " + write("point.json", point) + " --pred-xyz " + pred,
      {"point.json: [1]: a hand whose IMR bones average 0 m is no hand: its joints all but coincide"});
  nlohmann::json huge = list_of(f.pred);
  for (auto& joint : huge[1]) joint[0] = 1e300;
  expect_rejected(
      "eval --gt-xyz " + gt + " --pred-xyz " + write("huge.json", huge),
      {"huge.json: [1] against " + gt + ": joint coordinates too large to evaluate (errors overflow)"});
  // The submission form is for predictions only, and needs matching lists.
  const nlohmann::json sub = nlohmann::json::array({list_of(f.pred), nlohmann::json::array({1, 2})});
  expect_rejected("eval --gt-xyz " + gt + " --pred-xyz " + write("sub.json", sub), {"sub.json", "verts_list has 2"});
  expect_rejected("eval --gt-xyz " + write("gtsub.json", nlohmann::json::array({list_of({f.gt[0], f.gt[1]}), list_of({f.gt[0], f.gt[1]})})) +
                      " --pred-xyz " + pred,
                  {"gtsub.json", "[xyz_list, verts_list]"});
  // Intrinsics: count and values.
  nlohmann::json Ks = nlohmann::json::array();
  for (const auto& K : f.K) Ks.push_back(K_json(K));
  nlohmann::json short_K = Ks;
  short_K.erase(0);
  expect_rejected("eval --gt-xyz " + gt + " --pred-xyz " + pred + " --gt-K " + write("k2.json", short_K),
                  {"k2.json", "has 2 samples"});
  nlohmann::json zero_f = Ks;
  zero_f[1][1][1] = 0;
  expect_rejected("eval --gt-xyz " + gt + " --pred-xyz " + pred + " --gt-K " + write("kf.json", zero_f),
                  {"kf.json", "[1]", "focal lengths must be positive"});
  expect_rejected("eval --gt-xyz " + gt + " --pred-xyz " + pred + " --gt-K " + write("kobj.json", std::string("{}")),
                  {"kobj.json", "expected a list"});
  expect_rejected("eval --gt-xyz " + gt + " --pred-xyz " + pred + " --gt-boxes " + gt, {"go together"});
  expect_rejected("eval --gt-xyz " + gt + " --pred-xyz " + pred + " --gt-boxes " + gt + " --pred-boxes " + gt,
                  {"gt_xyz.json", "[0][0]", "expected 4 numbers"});
  // A box of 1e300 px had an area of inf and an IoU of NaN with itself: a miss, exit 0.
  const std::string boxes =
      write("boxes.json", std::string("[[10, 10, 40, 50], [[0, 0, 1e300, 1e300]], []]"));
  expect_rejected(
      "eval --gt-xyz " + gt + " --pred-xyz " + pred + " --gt-boxes " + boxes + " --pred-boxes " + boxes,
      {"boxes.json: [1][0][2]: 1e+300 px is beyond any image (a pixel coordinate is within 1e+07 of 0)"});
  expect_rejected("eval --gt-xyz " + dir_.string() + " --pred-xyz " + pred, {"is a directory"});
}

// Poses in millimetres where the files hold metres gave every metric a thousand times too large
// (or, for the ground truth, the predictions' error against hands a metre long), without a word.
// A file whose median hand is larger than any hand is refused; a few wild predictions are not.
TEST_F(CliSolveEval, EvalRefusesPosesThatAreNotInMetres) {
  std::mt19937 rng(45);
  const EvalFiles f = eval_files(rng, 5);
  auto times = [](std::vector<Joints3d> poses, double k, size_t count) {
    for (size_t i = 0; i < count; ++i) poses[i] *= k;
    return poses;
  };
  const std::string gt = write("gt_xyz.json", list_of(f.gt)), pred = write("pred_xyz.json", list_of(f.pred));
  const std::string gt_mm = write("gt_mm.json", list_of(times(f.gt, 1000, 5)));
  const std::string pred_mm = write("pred_mm.json", list_of(times(f.pred, 1000, 5)));
  const std::string median = "its median hand's IMR bones average ";
  const std::string tail = " m, where a person's average about 0.03 m: joints are metres (millimetres?)";
  for (const auto& [g, p, named] : {std::tuple{gt, pred_mm, pred_mm}, {gt_mm, pred, gt_mm}}) {
    const CliRun r = run("eval --gt-xyz " + g + " --pred-xyz " + p);
    EXPECT_EQ(r.rc, 2) << r.err;
    EXPECT_NE(r.err.find(named + ": " + median), std::string::npos) << r.err;
    EXPECT_NE(r.err.find(tail), std::string::npos) << r.err;
    EXPECT_EQ(r.out, "");
  }
  // The message gives the median, in metres.
  std::vector<double> s;
  for (const Joints3d& p : f.pred) s.push_back(imr_scale(p) * 1000);
  std::sort(s.begin(), s.end());
  char m[32];
  std::snprintf(m, sizeof m, "%.3g", s[2]);
  EXPECT_NE(run("eval --gt-xyz " + gt + " --pred-xyz " + pred_mm).err.find(median + m + tail),
            std::string::npos);
  // Two of five predictions a thousand times too large are wild predictions, measured as such.
  const CliRun wild =
      run("eval --gt-xyz " + gt + " --pred-xyz " + write("wild.json", list_of(times(f.pred, 1000, 2))));
  EXPECT_EQ(wild.rc, 0) << wild.err;
}

}  // namespace
}  // namespace scalehp
