// `scalehp infer` (and the model loader under it) as a user runs it, on the
// tiny golden model: good inputs give SPEC §1 JSON; every kind of bad input
// gives a message and exit code 2 — never a crash, a hang or a NaN.
#include <gtest/gtest.h>
#include <poll.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <csignal>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <random>
#include <sstream>

#include "cli_fixture.h"
#include "error.h"
#include "hand_json.h"
#include "model.h"
#include "scalehp.h"
#include "vk_context.h"

namespace scalehp {
namespace {

namespace fs = std::filesystem;

const std::string kGolden = std::string(SCALEHP_TEST_DATA) + "/golden/tiny/";
const std::string kModel = kGolden + "model.safetensors";
const std::string kImage = kGolden + "image.png";
const std::string kK = "--K 129.8,129.8,58.5,37";

using test::CliRun;
using test::slurp;

// The "image" of each result of {"images": [...]}, in order.
std::vector<std::string> image_names(const std::string& json) {
  std::vector<std::string> names;
  const nlohmann::json doc = nlohmann::json::parse(json);  // alive through the loop
  for (const auto& im : doc.at("images")) names.push_back(im.at("image"));
  return names;
}

std::vector<uint8_t> bytes_of(const std::string& p) {
  const std::string s = slurp(p);
  return {s.begin(), s.end()};
}

// A copy of the model file with its header edited and some tensors' bytes zeroed.
void rewrite_model(const std::string& src, const std::string& dst, const std::function<void(nlohmann::json&)>& edit,
                   const std::vector<std::string>& zero = {}) {
  std::vector<uint8_t> b = bytes_of(src);
  uint64_t n = 0;
  std::memcpy(&n, b.data(), 8);
  nlohmann::json header = nlohmann::json::parse(b.begin() + 8, b.begin() + 8 + long(n));
  std::vector<uint8_t> data(b.begin() + 8 + long(n), b.end());
  for (const std::string& t : zero) {
    const auto& off = header.at(t).at("data_offsets");
    std::fill(data.begin() + off[0].get<long>(), data.begin() + off[1].get<long>(), 0);
  }
  edit(header);
  // Entries the edit removed take their bytes with them: the data section stays the
  // tensors end to end.
  const nlohmann::json before = nlohmann::json::parse(b.begin() + 8, b.begin() + 8 + long(n));
  for (auto it = before.rbegin(); it != before.rend(); ++it) {
    if (it.key() == "__metadata__" || header.contains(it.key())) continue;
    const int64_t begin = it.value().at("data_offsets")[0], end = it.value().at("data_offsets")[1];
    data.erase(data.begin() + begin, data.begin() + end);
    for (auto& [name, e] : header.items())
      if (name != "__metadata__" && e.at("data_offsets")[0].get<int64_t>() >= end)
        e["data_offsets"] = {e["data_offsets"][0].get<int64_t>() - (end - begin),
                             e["data_offsets"][1].get<int64_t>() - (end - begin)};
  }
  std::string h = header.dump();
  while (h.size() % 8) h += ' ';
  const uint64_t len = h.size();
  std::ofstream f(dst, std::ios::binary);
  f.write(reinterpret_cast<const char*>(&len), 8);
  f.write(h.data(), long(h.size()));
  f.write(reinterpret_cast<const char*>(data.data()), long(data.size()));
}

void edit_config(nlohmann::json& header, const std::function<void(nlohmann::json&)>& edit) {
  nlohmann::json cfg = nlohmann::json::parse(header["__metadata__"]["scalehp.config"].get<std::string>());
  edit(cfg);
  header["__metadata__"]["scalehp.config"] = cfg.dump();
}

class InferCli : public test::CliTest {
 protected:
  std::string write(const std::string& name, const std::vector<uint8_t>& b) {
    std::ofstream(path(name), std::ios::binary).write(reinterpret_cast<const char*>(b.data()), long(b.size()));
    return path(name);
  }
  std::string write_image(const std::string& name, const cv::Mat& m) {
    EXPECT_TRUE(cv::imwrite(path(name), m));
    return path(name);
  }
  // build/scalehp infer on the CPU backend unless `extra` says otherwise.
  CliRun infer(const std::string& image, const std::string& extra = "", const std::string& model = kModel) {
    return run("infer '" + image + "' --model '" + model + "' " + kK + " --backend cpu --json " + extra);
  }
  // A 2-frame clip of the test image at `name` (MP4 or QuickTime, in `fourcc`), and at `turned`
  // a copy whose track header says to show it turned by 90 degrees, as ffmpeg's rotate=90
  // writes it; false if OpenCV writes no such clip.
  bool write_turned_clip(const std::string& name, int fourcc, const std::string& turned) {
    const cv::Mat frame = cv::imread(kImage);
    {
      cv::VideoWriter w(path(name), fourcc, 10, frame.size());
      if (!w.isOpened()) return false;
      for (int i = 0; i < 2; ++i) w.write(frame);
    }
    std::vector<uint8_t> b = bytes_of(path(name));
    const char kTkhd[] = "tkhd";
    const auto tkhd = std::search(b.begin(), b.end(), kTkhd, kTkhd + 4);
    EXPECT_NE(tkhd, b.end());
    EXPECT_EQ(tkhd[4], 0);  // version 0: the matrix 44 bytes after the box's type
    if (tkhd == b.end() || tkhd[4] != 0) return false;
    const int32_t matrix[9] = {0, -65536, 0, 65536, 0, 0, 0, 0, 1 << 30};
    for (int k = 0; k < 9; ++k)
      for (int byte = 0; byte < 4; ++byte)
        tkhd[44 + 4 * k + byte] = uint8_t(uint32_t(matrix[k]) >> (24 - 8 * byte));
    write(turned, b);
    return true;
  }
  // A bad-input run: exit 2, one "error"/"scalehp" line that mentions `what`.
  void expect_refused(const CliRun& r, const std::string& what) {
    EXPECT_EQ(r.rc, 2) << r.err;
    EXPECT_NE(r.err.find(what), std::string::npos) << "stderr: " << r.err;
    EXPECT_EQ(r.out.find("nan"), std::string::npos);
  }
};

TEST_F(InferCli, GoodImageGivesSpecJson) {
  const CliRun r = infer(kImage, "--out '" + path("out") + "'");
  ASSERT_EQ(r.rc, 0) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_EQ(j["hands"].size(), 3u);
  for (const auto& h : j["hands"]) {
    for (const char* k : {"score", "box", "joints_2d", "joints_rel", "scale", "root_cam", "joints_cam", "degenerate",
                          "joints_behind_camera"})
      ASSERT_TRUE(h.contains(k)) << k;
    int behind = 0;  // the count is the joints' own
    if (!h["degenerate"].get<bool>())
      for (const auto& q : h["joints_cam"]) behind += q[2].get<double>() <= 0.0 ? 1 : 0;
    EXPECT_EQ(h["joints_behind_camera"].get<int>(), behind);
  }
  EXPECT_EQ(j["hands"][0]["joints_2d"].size(), 21u);
  EXPECT_TRUE(fs::exists(path("out/image_overlay.png")));
  EXPECT_TRUE(fs::exists(path("out/image_metric.png")));
  EXPECT_TRUE(fs::exists(path("out/image.json")));
}

// An image's JSON with "K" added is `scalehp solve`'s input (its help says so): solve passes
// over the keys infer writes and solves each hand to the joints infer printed.
TEST_F(InferCli, ItsJsonWithKAddedIsSolvesInput) {
  const CliRun r = infer(kImage);
  ASSERT_EQ(r.rc, 0) << r.err;
  nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_EQ(j["hands"].size(), 3u);
  j["K"] = {{129.8, 0.0, 58.5}, {0.0, 129.8, 37.0}, {0.0, 0.0, 1.0}};
  std::ofstream(path("hands.json")) << j.dump();
  const CliRun s = run("solve '" + path("hands.json") + "'");
  ASSERT_EQ(s.rc, 0) << s.err;
  const nlohmann::json solved = nlohmann::json::parse(s.out);
  ASSERT_EQ(solved["hands"].size(), 3u);
  int solved_hands = 0;
  for (std::size_t k = 0; k < 3; ++k) {
    EXPECT_EQ(solved["hands"][k]["degenerate"], j["hands"][k]["degenerate"]) << "hand " << k;
    if (j["hands"][k]["degenerate"].get<bool>()) continue;
    ++solved_hands;
    for (int q = 0; q < 21; ++q)
      for (int c = 0; c < 3; ++c)
        EXPECT_NEAR(solved["hands"][k]["joints_cam"][q][c].get<double>(),
                    j["hands"][k]["joints_cam"][q][c].get<double>(), 1e-9)
            << "hand " << k << " joint " << q;
  }
  EXPECT_GT(solved_hands, 0);
}

TEST_F(InferCli, DirectoriesAreReadInOrderWithOneResultPerImage) {
  fs::create_directories(path("dir"));
  fs::copy_file(kImage, path("dir/b.png"));
  fs::copy_file(kImage, path("dir/a.png"));
  const CliRun r = infer(path("dir"));
  ASSERT_EQ(r.rc, 0) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_EQ(j["images"].size(), 2u);
  EXPECT_NE(j["images"][0]["image"].get<std::string>().find("a.png"), std::string::npos);
  EXPECT_EQ(j["images"][0]["hands"], j["images"][1]["hands"]);
  // A photo OpenCV cannot read is reported, not skipped; the others still run.
  write("dir/c.HEIC", {0, 0, 0, 0x18, 'f', 't', 'y', 'p', 'h', 'e', 'i', 'c', 0, 0, 0, 0});
  const CliRun heic = infer(path("dir"));
  EXPECT_EQ(heic.rc, 2) << heic.err;
  EXPECT_EQ(nlohmann::json::parse(heic.out)["images"].size(), 2u);
  EXPECT_NE(heic.err.find("c.HEIC: a HEIF/HEIC image, which OpenCV cannot decode"), std::string::npos)
      << heic.err;
}

// Inputs that share a name (the same file name in two directories, x.png
// beside x.jpg) get --out files of their own, never each other's.
// A directory that cannot be listed is said to be so, not to hold no images.
TEST_F(InferCli, ADirectoryThatCannotBeReadIsSaidToBeUnreadable) {
  fs::create_directories(path("locked"));
  fs::copy_file(kImage, path("locked/a.png"));
  fs::permissions(path("locked"), fs::perms::none);
  std::string as;  // nobody may read the binary and the model, not the directory
  if (!unprivileged(&as, {kModel})) GTEST_SKIP() << "root, and nobody cannot run the tool";
  const CliRun r =
      run("infer '" + path("locked") + "' --model '" + kModel + "' " + kK + " --backend cpu", as);
  fs::permissions(path("locked"), fs::perms::owner_all);
  expect_refused(r, path("locked") + ": cannot read the directory: Permission denied");
  EXPECT_EQ(r.err.find("holds no images"), std::string::npos) << r.err;
}

// An image and a model can come through a pipe (`cat hand.jpg | scalehp infer
// /dev/stdin`, or `-`), which cannot seek: they were refused with "cannot read".
TEST_F(InferCli, ImagesAndModelsAreReadFromPipes) {
  const CliRun file = infer(kImage);
  ASSERT_EQ(file.rc, 0) << file.err;
  const CliRun image = run("infer /dev/stdin --model '" + kModel + "' " + kK + " --backend cpu --json",
                           "cat '" + kImage + "' |");
  ASSERT_EQ(image.rc, 0) << image.err;
  EXPECT_EQ(nlohmann::json::parse(image.out)["hands"], nlohmann::json::parse(file.out)["hands"]);
  const CliRun model = run("infer '" + kImage + "' --model /dev/stdin " + kK + " --backend cpu --json",
                           "cat '" + kModel + "' |");
  ASSERT_EQ(model.rc, 0) << model.err;
  EXPECT_EQ(nlohmann::json::parse(model.out)["hands"], nlohmann::json::parse(file.out)["hands"]);
  const CliRun cut = run("infer /dev/stdin --model '" + kModel + "' " + kK + " --backend cpu --json",
                         "head -c 300 '" + kImage + "' |");
  expect_refused(cut, "/dev/stdin: truncated PNG (no IEND chunk)");
  // "-" is standard input, as for most tools that read files.
  const CliRun dash =
      run("infer - --model '" + kModel + "' " + kK + " --backend cpu --json", "cat '" + kImage + "' |");
  ASSERT_EQ(dash.rc, 0) << dash.err;
  EXPECT_EQ(nlohmann::json::parse(dash.out)["hands"], nlohmann::json::parse(file.out)["hands"]);
}

// An --out that cannot be made says why, before the model runs.
TEST_F(InferCli, AnOutDirectoryThatCannotBeMadeSaysWhy) {
  std::ofstream(path("file")) << "x";
  const CliRun file = infer(kImage, "--out '" + path("file") + "'");
  expect_refused(file, "--out " + path("file") + ": cannot create the directory: Not a directory");
  const CliRun under = infer(kImage, "--out '" + path("file/sub") + "'");
  expect_refused(under, "--out " + path("file/sub") + ": cannot create the directory: Not a directory");
  // a link to nothing said "File exists"
  fs::create_symlink(path("gone"), path("link"));
  expect_refused(infer(kImage, "--out '" + path("link") + "'"),
                 "--out " + path("link") + ": cannot create the directory: a broken symbolic link (to " +
                     path("gone") + ")");
  std::string as;
  if (!unprivileged(&as, {kModel, kImage})) GTEST_SKIP() << "root, and nobody cannot run the tool";
  fs::create_directories(path("ro"));
  fs::permissions(path("ro"), fs::perms::owner_read | fs::perms::owner_exec | fs::perms::others_read |
                                  fs::perms::others_exec);
  const CliRun ro = run("infer '" + kImage + "' --model '" + kModel + "' " + kK + " --backend cpu --out '" +
                            path("ro/new") + "'",
                        as);
  expect_refused(ro, "--out " + path("ro/new") + ": cannot create the directory: Permission denied");
  EXPECT_EQ(ro.err.find("backend:"), std::string::npos) << "the model ran first: " << ro.err;
  // an existing directory that cannot be written into: said before the model loads as well
  const CliRun into = run(
      "infer '" + kImage + "' --model '" + kModel + "' " + kK + " --backend cpu --out '" + path("ro") + "'",
      as);
  expect_refused(into, "--out " + path("ro") + ": cannot write into the directory: Permission denied");
  EXPECT_EQ(into.err.find("backend:"), std::string::npos) << "the model ran first: " << into.err;
}

TEST_F(InferCli, OutputsOfInputsWithOneNameDoNotOverwriteEachOther) {
  fs::create_directories(path("a"));
  fs::create_directories(path("b"));
  fs::copy_file(kImage, path("a/x.png"));
  cv::Mat flipped;
  cv::flip(cv::imread(kImage), flipped, 1);
  write_image("b/x.png", flipped);
  write_image("x.jpg", flipped);
  const CliRun r =
      infer(path("a"), "'" + path("b") + "' '" + path("x.jpg") + "' --out '" + path("out") + "'");
  ASSERT_EQ(r.rc, 0) << r.err;
  const std::vector<std::pair<std::string, std::string>> want = {
      {"x", "a/x.png"}, {"x-2", "b/x.png"}, {"x-3", "x.jpg"}};
  const nlohmann::json all = nlohmann::json::parse(r.out)["images"];
  ASSERT_EQ(all.size(), want.size());
  for (size_t i = 0; i < want.size(); ++i) {
    const auto& [stem, input] = want[i];
    EXPECT_TRUE(fs::exists(path("out/" + stem + "_overlay.png"))) << stem;
    EXPECT_TRUE(fs::exists(path("out/" + stem + "_metric.png"))) << stem;
    const nlohmann::json j = nlohmann::json::parse(slurp(path("out/" + stem + ".json")));
    EXPECT_EQ(j["image"], path(input)) << stem;
    EXPECT_EQ(j, all[i]) << stem;
  }
  EXPECT_NE(r.err.find(path("b/x.png") + ": written as x-2_*"), std::string::npos) << r.err;
  EXPECT_NE(all[0]["hands"], all[1]["hands"]);  // the two x.png differ
}

// File names are bytes: one that is not UTF-8 (Latin-1 "h\xff.png") is run,
// and the JSON, which must be UTF-8, says U+FFFD for the byte.
TEST_F(InferCli, FileNamesThatAreNotUtf8AreRunAndWrittenAsUtf8) {
  const std::string name = "h\xffx.png";
  fs::copy_file(kImage, path(name));
  const CliRun r = infer(path(name), "--out '" + path("out") + "'");
  ASSERT_EQ(r.rc, 0) << r.err;
  const std::string shown = path("h\xef\xbf\xbdx.png");
  EXPECT_EQ(nlohmann::json::parse(r.out)["image"], shown);
  EXPECT_EQ(nlohmann::json::parse(slurp(path("out/h\xffx.json")))["image"], shown);
  EXPECT_TRUE(fs::exists(path("out/h\xffx_overlay.png")));
}

// An MJPG AVI at `file` of `frames` frames of the test image; false if OpenCV cannot write one.
bool write_clip(const std::string& file, int frames) {
  const cv::Mat frame = cv::imread(kImage);
  cv::VideoWriter w(file, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 10, frame.size());
  for (int i = 0; i < frames; ++i) w.write(frame);
  return w.isOpened();
}

TEST_F(InferCli, VideoFilesGiveOneResultPerFrame) {
  ASSERT_TRUE(write_clip(path("clip.avi"), 3));
  const CliRun r = infer(path("clip.avi"), "--out '" + path("frames") + "'");
  ASSERT_EQ(r.rc, 0) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_EQ(j["images"].size(), 3u);
  EXPECT_NE(j["images"][2]["image"].get<std::string>().find("clip.avi#2"), std::string::npos);
  EXPECT_TRUE(fs::exists(path("frames/clip_000002_overlay.png")));
  for (const auto& im : j["images"]) EXPECT_EQ(im["hands"].size(), 3u);
}

// A directory's videos are read too, in name order among its images.
TEST_F(InferCli, DirectoriesOfImagesAndVideosAreReadInNameOrder) {
  fs::create_directories(path("dir"));
  fs::copy_file(kImage, path("dir/a.png"));
  ASSERT_TRUE(write_clip(path("dir/b.avi"), 2));
  fs::copy_file(kImage, path("dir/c.png"));
  std::ofstream(path("dir/notes.txt")) << "not an input";
  const CliRun r = infer(path("dir"), "--out '" + path("out") + "'");
  ASSERT_EQ(r.rc, 0) << r.err;
  EXPECT_EQ(image_names(r.out), (std::vector<std::string>{path("dir/a.png"), path("dir/b.avi#0"),
                                                          path("dir/b.avi#1"), path("dir/c.png")}));
  EXPECT_TRUE(fs::exists(path("out/b_000001_overlay.png")));
  fs::create_directories(path("empty"));
  std::ofstream(path("empty/notes.txt")) << "not an input";
  expect_refused(infer(path("empty")), path("empty") + ": directory holds no images or videos");
}

// A directory's images are known by every extension OpenCV's imread knows: a .jpe, a .pfm or
// an .exr, each read when named, was passed over in a directory without a word. What a
// directory holds and infer does not read (its subdirectories, files of other names) is said.
// Its images give {"images": [...]}, however many there are: a folder of one image gave a
// lone result, another document for the same command.
TEST_F(InferCli, ADirectoryReadsEveryImageKindAndSaysWhatItLeavesOut) {
  fs::create_directories(path("dir/sub"));
  const cv::Mat img = cv::imread(kImage);
  ASSERT_TRUE(cv::imwrite(path("photo.jpg"), img));
  fs::copy_file(path("photo.jpg"), path("dir/b.jpe"));
  fs::copy_file(path("photo.jpg"), path("dir/bb.JFIF"));  // a browser's name for a JPEG
  cv::Mat f;
  img.convertTo(f, CV_32FC3, 1.0 / 255);
  ASSERT_TRUE(cv::imwrite(path("dir/c.pfm"), f));
  fs::copy_file(kImage, path("dir/a.png"));
  std::ofstream(path("dir/notes.txt")) << "not an input";
  fs::copy_file(kImage, path("dir/sub/d.png"));
  const CliRun r = infer(path("dir"));
  ASSERT_EQ(r.rc, 0) << r.err;
  EXPECT_EQ(image_names(r.out), (std::vector<std::string>{path("dir/a.png"), path("dir/b.jpe"),
                                                          path("dir/bb.JFIF"), path("dir/c.pfm")}));
  EXPECT_NE(r.err.find("note: " + path("dir") +
                       ": 1 subdirectory (such as sub) not read: a directory's own files only; name one to "
                       "read it; 1 other file (such as notes.txt) left out: neither an image's name nor a "
                       "video\n"),
            std::string::npos)
      << r.err;
  for (const char* name : {"dir/b.jpe", "dir/bb.JFIF", "dir/c.pfm"}) {
    const CliRun one = infer(path(name));
    ASSERT_EQ(one.rc, 0) << one.err;
    EXPECT_EQ(nlohmann::json::parse(one.out)["image"], path(name));  // named: its result alone
  }
  const CliRun sub = infer(path("dir/sub"));
  ASSERT_EQ(sub.rc, 0) << sub.err;
  const nlohmann::json j = nlohmann::json::parse(sub.out);
  ASSERT_EQ(j["images"].size(), 1u) << sub.out;
  EXPECT_EQ(j["images"][0]["image"], path("dir/sub/d.png"));
  // A directory whose one image fails still gives its document, empty (it printed nothing).
  fs::create_directories(path("bad"));
  std::ofstream(path("bad/x.jpg")) << "not a JPEG";
  const CliRun bad = infer(path("bad"));
  EXPECT_EQ(bad.rc, 2) << bad.err;
  EXPECT_EQ(nlohmann::json::parse(bad.out), nlohmann::json::parse(R"({"images": []})")) << bad.out;
}

// A video's frames are written as VIDEO_000000_*, ...: an image of that name (a frame saved
// beside its clip) overwrote the frame's files, or they its, whichever came later. The image
// now takes another name, whether it comes before the video or after it.
TEST_F(InferCli, AnImageNamedAsAVideosFrameIsWrittenUnderAnotherName) {
  fs::create_directories(path("a"));
  fs::create_directories(path("b"));
  ASSERT_TRUE(write_clip(path("b/v.avi"), 2));
  fs::copy_file(kImage, path("a/v_000001.png"));
  const CliRun r = run("infer '" + path("a") + "' '" + path("b") + "' --model '" + kModel + "' " + kK +
                       " --backend cpu --json --out '" + path("out") + "'");
  ASSERT_EQ(r.rc, 0) << r.err;
  EXPECT_EQ(nlohmann::json::parse(r.out)["images"].size(), 3u);
  EXPECT_EQ(nlohmann::json::parse(slurp(path("out/v_000001.json")))["image"], path("b/v.avi") + "#1");
  EXPECT_EQ(nlohmann::json::parse(slurp(path("out/v_000001-2.json")))["image"], path("a/v_000001.png"));
  EXPECT_NE(r.err.find("note: " + path("a/v_000001.png") +
                       ": written as v_000001-2_* (a frame of the video named v.* is written as v_000001)"),
            std::string::npos)
      << r.err;
}

// A video through a FIFO (a camera's pipe) gives its bytes once: its header was read ahead for
// the progress bar's frame count, and the run then waited forever for the frames that read
// had taken. Per-frame intrinsics, which need the frames counted first, are refused for one.
TEST_F(InferCli, AVideoThroughAFifoIsReadOnce) {
  ASSERT_TRUE(write_clip(path("clip.avi"), 3));
  ASSERT_EQ(::mkfifo(path("cam.avi").c_str(), 0600), 0);
  const CliRun r =
      run("infer '" + path("cam.avi") + "' --model '" + kModel + "' " + kK + " --backend cpu --json",
          "(cat '" + path("clip.avi") + "' > '" + path("cam.avi") + "' &); timeout 120");
  ASSERT_EQ(r.rc, 0) << r.err;
  EXPECT_EQ(nlohmann::json::parse(r.out)["images"].size(), 3u);
  EXPECT_EQ(r.err.find("declares"), std::string::npos) << r.err;  // no header was read to declare a count
  // Its count is not known until it is read: "1/?", not "1/0", and then the count read.
  EXPECT_NE(r.err.find("infer  [............................]  1/?  "), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("]  3/3  "), std::string::npos) << r.err;
  EXPECT_EQ(r.err.find("/0  "), std::string::npos) << r.err;
  std::ofstream(path("K.json"))
      << "[[[129.8,0,58.5],[0,129.8,37],[0,0,1]],[[129.8,0,58.5],[0,129.8,37],[0,0,1]]]";
  expect_refused(run("infer '" + path("cam.avi") + "' --model '" + kModel + "' --K-json '" + path("K.json") +
                     "' --backend cpu --json"),
                 path("cam.avi") +
                     ": is a FIFO, whose frames are read once: they cannot be counted beforehand for a K "
                     "apiece; give one K for them all");
}

// A run that cannot go on (a file under --out that cannot be written: a full disk, here a
// folder in the way) ends with exit 1 and the images printed so far one closed JSON
// document; it was left open mid-array.
TEST_F(InferCli, ARunEndedByAnErrorLeavesItsJsonClosed) {
  fs::create_directories(path("dir"));
  fs::copy_file(kImage, path("dir/a.png"));
  fs::copy_file(kImage, path("dir/b.png"));
  fs::create_directories(path("out/b_overlay.png"));
  const CliRun r = infer(path("dir"), "--out '" + path("out") + "'");
  EXPECT_EQ(r.rc, 1) << r.err;
  EXPECT_NE(r.err.find("cannot write " + path("out/b_overlay.png")), std::string::npos) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_EQ(j["images"].size(), 1u);
  EXPECT_EQ(j["images"][0]["image"], path("dir/a.png"));
}

// An option given an empty value read as the option left out: --out "" wrote nothing with
// exit 0, --model "" ran the bundled model. A video that is not there says so, as an image does.
TEST_F(InferCli, AnEmptyValueAndAMissingVideoAreRefusedByName) {
  expect_refused(infer(kImage, "--out ''"), "--out needs a value, got an empty one");
  expect_refused(infer(kImage, "", ""), "--model needs a value, got an empty one");
  expect_refused(infer(path("gone.mp4")),
                 path("gone.mp4") + ": cannot open the video: No such file or directory");
}

// Hidden files are left out, as a shell's * leaves them: a folder copied from
// a Mac holds ._NAME.jpg (AppleDouble metadata, no image) beside each image,
// and each was a failed input (exit 2). Named, one is read as any file.
TEST_F(InferCli, HiddenFilesOfADirectoryAreLeftOutAndSaidSo) {
  fs::create_directories(path("mac"));
  fs::copy_file(kImage, path("mac/IMG_0001.png"));
  std::ofstream(path("mac/._IMG_0001.png")) << std::string("\0\x05\x16\x07\0\x02\0\0Mac OS X        ", 24);
  fs::copy_file(kImage, path("mac/.hidden.png"));
  std::ofstream(path("mac/.DS_Store")) << "Bud1";
  const CliRun r = infer(path("mac"));
  ASSERT_EQ(r.rc, 0) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  EXPECT_EQ(j["images"][0]["image"], path("mac/IMG_0001.png"));
  EXPECT_NE(r.err.find("note: " + path("mac") +
                       ": 2 hidden files (a name starting with '.', such as ._IMG_0001.png) left out: name "
                       "one to read it"),
            std::string::npos)
      << r.err;
  const CliRun named = infer(path("mac/.hidden.png"));
  ASSERT_EQ(named.rc, 0) << named.err;
  EXPECT_EQ(nlohmann::json::parse(named.out)["image"], path("mac/.hidden.png"));
  fs::remove(path("mac/IMG_0001.png"));
  expect_refused(infer(path("mac")),
                 path("mac") +
                     ": directory holds no images or videos; 2 hidden files (a name starting "
                     "with '.', such as ._IMG_0001.png) left out: name one to read it");
}

// Entries of a directory that bear an image's or a video's name but are no file to read (a
// broken link, a FIFO, which would wait for a writer, a folder) were passed over without a
// word: a folder of links to an unmounted drive was "no images or videos", and a few broken
// links among good ones a shorter run that said nothing.
TEST_F(InferCli, EntriesNamedAsImagesThatAreNotFilesAreLeftOutAndSaidSo) {
  fs::create_directories(path("links/sub.png"));
  fs::create_symlink(path("gone/IMG_0002.png"), path("links/IMG_0002.png"));
  ASSERT_EQ(::mkfifo(path("links/cam.mp4").c_str(), 0600), 0);
  std::ofstream(path("links/notes.txt")) << "not an input: counted apart";
  const std::string none = path("links") +
                           ": directory holds no images or videos; 3 entries with an image's or video's name "
                           "left out: not files (IMG_0002.png: a broken link, ...)";
  expect_refused(infer(path("links")), none);
  fs::remove(path("links/cam.mp4"));
  fs::remove(path("links/sub.png"));
  expect_refused(
      infer(path("links")),
      path("links") +
          ": directory holds no images or videos; 1 entry with an image's or video's name left out: "
          "not files (IMG_0002.png: a broken link)");
  fs::copy_file(kImage, path("links/IMG_0001.png"));
  ASSERT_EQ(::mkfifo(path("links/cam.mp4").c_str(), 0600), 0);
  const CliRun r = infer(path("links"));  // the FIFO is not opened: the run does not wait for it
  ASSERT_EQ(r.rc, 0) << r.err;
  EXPECT_EQ(nlohmann::json::parse(r.out)["images"][0]["image"], path("links/IMG_0001.png"));
  EXPECT_NE(
      r.err.find("note: " + path("links") +
                 ": 2 entries with an image's or video's name left out: not files (IMG_0002.png: a broken "
                 "link, ...); 1 other file (such as notes.txt) left out: neither an image's name nor a "
                 "video\n"),
      std::string::npos)
      << r.err;
}

// A video is known by its bytes where its name does not say it: a clip saved
// as .bin was decoded as an image ("not an image OpenCV can decode"), and one
// through standard input likewise. In a directory, a file of another extension
// is read as a video only if it holds one (a TypeScript .ts does not).
TEST_F(InferCli, AVideoIsKnownByItsBytesWhateverItsName) {
  ASSERT_TRUE(write_clip(path("clip.avi"), 2));
  fs::copy_file(path("clip.avi"), path("clip.bin"));
  const CliRun r = infer(path("clip.bin"));
  ASSERT_EQ(r.rc, 0) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_EQ(j["images"].size(), 2u);
  EXPECT_EQ(j["images"][1]["image"], path("clip.bin") + "#1");
  fs::create_directories(path("dir"));
  fs::copy_file(path("clip.avi"), path("dir/b.dat"));
  fs::copy_file(kImage, path("dir/a.png"));
  std::ofstream(path("dir/app.ts")) << "export const x = 1;\n";
  const CliRun dir = infer(path("dir"));
  ASSERT_EQ(dir.rc, 0) << dir.err;
  EXPECT_EQ(image_names(dir.out),
            (std::vector<std::string>{path("dir/a.png"), path("dir/b.dat#0"), path("dir/b.dat#1")}));
  // Standard input: a file behind it is read as a video; a pipe cannot be read
  // ahead, so a video through one is refused by its name.
  const std::string stdin_args = "infer - --model '" + kModel + "' " + kK + " --backend cpu --json";
  const CliRun file = run(stdin_args + " < '" + path("clip.avi") + "'");
  ASSERT_EQ(file.rc, 0) << file.err;
  EXPECT_EQ(nlohmann::json::parse(file.out)["images"].size(), 2u);
  expect_refused(run(stdin_args, "cat '" + path("clip.avi") + "' |"),
                 "error: /dev/stdin: an AVI video, not an image (`scalehp infer` reads a video from its "
                 "file, named with a video's extension or none)");
}

// A phone's portrait clip is stored landscape with a rotation in its track
// header; its frames are read as shown, turned (OpenCV applies the display
// matrix), as an image's EXIF orientation is applied: K is for that view.
TEST_F(InferCli, AVideosRotationIsAppliedAsAnImagesExifOrientationIs) {
  if (!write_turned_clip("clip.mp4", cv::VideoWriter::fourcc('m', 'p', '4', 'v'), "portrait.mp4"))
    GTEST_SKIP() << "OpenCV writes no MP4 here";
  // The encoder keeps even sizes: the stored frame's size is what clip.mp4 gives.
  const auto frame_size = [&](const std::string& file) {
    const CliRun r =
        run("infer '" + file + "' --model '" + kModel + "' --K 129.8,129.8,37,37 --backend cpu --json");
    EXPECT_EQ(r.rc, 0) << r.err;
    const nlohmann::json j = nlohmann::json::parse(r.out);
    EXPECT_EQ(j["images"].size(), 2u) << file;
    return std::pair<int, int>(j["images"][0]["width"], j["images"][0]["height"]);
  };
  const auto [width, height] = frame_size(path("clip.mp4"));
  EXPECT_NE(width, height);
  EXPECT_EQ(frame_size(path("portrait.mp4")), std::pair(height, width));
  // K of the stored (landscape) size for the upright frames: refused, saying why.
  const CliRun refused =
      run("infer '" + path("portrait.mp4") + "' --model '" + kModel + "' --K 129.8,129.8,37,37 --K-size " +
          std::to_string(width) + "," + std::to_string(height) + " --backend cpu");
  EXPECT_EQ(refused.rc, 2) << refused.err;
  EXPECT_NE(refused.err.find("the frame is " + std::to_string(height) + "x" + std::to_string(width)),
            std::string::npos)
      << refused.err;
  EXPECT_NE(refused.err.find("turned by the video's rotation: a portrait clip of a landscape calibration?"),
            std::string::npos)
      << refused.err;
}

// A K the frames' size refuses: the first frame says why and the rest of the
// video is left unread. Each frame was refused alike, a line apiece, and all
// were decoded for nothing (9000 lines for five minutes at 30 fps).
TEST_F(InferCli, AKTheVideosFramesRefuseIsSaidOnceNotPerFrame) {
  ASSERT_TRUE(write_clip(path("clip.avi"), 5));
  const CliRun r = run("infer '" + path("clip.avi") + "' '" + kImage + "' --model '" + kModel +
                       "' --K 1,1,1,1 --backend cpu --json");
  EXPECT_EQ(r.rc, 2) << r.err;
  std::vector<std::string> said;
  std::istringstream lines(r.err);
  for (std::string line; std::getline(lines, line);)
    if (line.rfind("error: ", 0) == 0 || line.rfind("note: ", 0) == 0) said.push_back(line);
  ASSERT_EQ(said.size(), 3u) << r.err;
  EXPECT_EQ(said[0].rfind("error: " + path("clip.avi") + "#0: --K: focal length fx = 1 px is absurd", 0), 0u)
      << said[0];
  EXPECT_EQ(
      said[1],
      "note: " + path("clip.avi") +
          ": its other frames left unread: of the same size, with the same K, they would be refused alike");
  EXPECT_EQ(said[2].rfind("error: " + kImage + ": --K: focal length", 0), 0u) << said[2];
  EXPECT_NE(r.err.find("2 of 2 inputs failed"), std::string::npos) << r.err;
  // Per-frame intrinsics differ frame by frame: each is checked.
  std::ofstream(path("K.json")) << "[[[1,0,1],[0,1,1],[0,0,1]], [[130,0,58],[0,130,37],[0,0,1]], "
                                   "[[1,0,1],[0,1,1],[0,0,1]], [[130,0,58],[0,130,37],[0,0,1]], "
                                   "[[130,0,58],[0,130,37],[0,0,1]]]";
  const CliRun each = run("infer '" + path("clip.avi") + "' --model '" + kModel + "' --K-json '" +
                          path("K.json") + "' --backend cpu --json");
  EXPECT_EQ(each.rc, 2) << each.err;
  EXPECT_EQ(nlohmann::json::parse(each.out)["images"].size(), 3u) << each.out;
  EXPECT_NE(each.err.find("2 of 5 inputs failed"), std::string::npos) << each.err;
}

// A 5-frame MJPG AVI of the test image, its header's frame counts set to
// `declared` (0: as written), cut to `keep` of its bytes before the index.
std::vector<uint8_t> avi_of_five(const std::string& tmp, uint32_t declared = 0, double keep = 1.0) {
  EXPECT_TRUE(write_clip(tmp, 5));
  std::vector<uint8_t> b = bytes_of(tmp);
  const auto at = [&](const char* tag) {
    return size_t(std::search(b.begin(), b.end(), tag, tag + 4) - b.begin());
  };
  if (declared) {  // avih's dwTotalFrames and strh's dwLength
    std::memcpy(b.data() + at("avih") + 8 + 16, &declared, 4);
    std::memcpy(b.data() + at("strh") + 8 + 32, &declared, 4);
  }
  if (keep < 1.0) b.resize(size_t(double(at("idx1")) * keep));
  return b;
}

// The frames decoded by OpenCV, read to the end.
int frames_decoded(const std::string& video) {
  cv::VideoCapture cap(video, cv::CAP_FFMPEG);
  cv::Mat m;
  int n = 0;
  while (cap.read(m)) ++n;
  return n;
}

// A file's declared frame count is often off (a truncated recording, an
// edited stream): infer reads every frame, and notes the difference; per-frame
// intrinsics are matched to the frames counted. The cut file's last frame is a
// JPEG cut short, refused as such a file is.
TEST_F(InferCli, VideosAreReadToTheirLastFrameWhateverTheHeaderDeclares) {
  setenv("OPENCV_FFMPEG_LOGLEVEL", "-8", 0);  // the cut file's last frame: FFmpeg's "overread"
  struct Case {
    const char* name;
    uint32_t declared;
    double keep;
  };
  for (const Case& c : {Case{"over.avi", 8, 1.0}, Case{"under.avi", 3, 1.0}, Case{"cut.avi", 0, 0.75}}) {
    const std::string v = write(c.name, avi_of_five(path("tmp.avi"), c.declared, c.keep));
    const int n = frames_decoded(v);
    cv::VideoCapture cap(v, cv::CAP_FFMPEG);
    const int declared = int(cap.get(cv::CAP_PROP_FRAME_COUNT));
    ASSERT_GT(n, 0) << c.name;
    ASSERT_NE(n, declared) << c.name << ": the case does not test what it says";
    const CliRun r = infer(v);
    const bool cut = c.keep < 1;
    ASSERT_EQ(r.rc, cut ? 2 : 0) << c.name << ": " << r.err;
    const nlohmann::json j = nlohmann::json::parse(r.out);
    const int good = cut ? n - 1 : n;
    ASSERT_EQ(int(j["images"].size()), good) << c.name;
    EXPECT_NE(j["images"][size_t(good - 1)]["image"].get<std::string>().find("#" + std::to_string(good - 1)),
              std::string::npos);
    EXPECT_NE(r.err.find(std::to_string(n) + (n == 1 ? " frame" : " frames") + " read; the file declares " +
                         std::to_string(declared)),
              std::string::npos)
        << r.err;
    if (cut) {
      EXPECT_NE(r.err.find("error: " + v + "#" + std::to_string(n - 1) +
                           ": truncated JPEG (no end-of-image marker)"),
                std::string::npos)
          << r.err;
    }
  }
  // One K per frame: the frames are counted, and the header's 8 are refused.
  const std::string v = path("over.avi");
  const int n = frames_decoded(v);
  const std::string K = "[[129.8, 0, 58.5], [0, 129.8, 37], [0, 0, 1]]";
  auto with_Ks = [&](int count) {
    std::string list = "[" + K;
    for (int i = 1; i < count; ++i) list += ", " + K;
    std::ofstream(path("K.json")) << list << "]";
    return run("infer '" + v + "' --model '" + kModel + "' --K-json '" + path("K.json") +
               "' --backend cpu --json");
  };
  const CliRun good = with_Ks(n);
  ASSERT_EQ(good.rc, 0) << good.err;
  EXPECT_EQ(int(nlohmann::json::parse(good.out)["images"].size()), n);
  expect_refused(with_Ks(8), "holds 8 intrinsics for " + std::to_string(n) + " images");
}

// Video decoding is a module loaded for videos only: a copy of the binary
// without it still runs images, and refuses a video in one line, exit 1.
TEST_F(InferCli, VideoModuleIsLoadedForVideosOnly) {
  const fs::path bin = dir_ / "bin" / "scalehp";
  fs::create_directories(bin.parent_path());
  fs::copy_file(SCALEHP_CLI, bin);
  const std::string args = "--model '" + kModel + "' " + kK + " --backend cpu --json";
  const CliRun image = run("infer '" + kImage + "' " + args, "", bin.string());
  EXPECT_EQ(image.rc, 0) << image.err;
  ASSERT_TRUE(write_clip(path("clip.avi"), 1));
  const CliRun video = run("infer '" + path("clip.avi") + "' " + args, "", bin.string());
  EXPECT_EQ(video.rc, 1) << video.err;
  EXPECT_NE(video.err.find("needs the video module libscalehp_video.so"), std::string::npos) << video.err;
  EXPECT_NE(video.err.find((bin.parent_path() / "libscalehp_video.so").string()), std::string::npos)
      << video.err;
  EXPECT_EQ(std::count(video.err.begin(), video.err.end(), '\n'), 1) << video.err;
}

// The AVI of avi_of_five cut after its headers: it opens, and no frame decodes.
std::vector<uint8_t> avi_of_no_frame(const std::string& tmp) {
  std::vector<uint8_t> b = avi_of_five(tmp);
  const std::string movi = "movi";
  b.resize(size_t(std::search(b.begin(), b.end(), movi.begin(), movi.end()) - b.begin()) + movi.size());
  return b;
}

// Each line of `err` that is not the backend's or the progress bar's.
std::vector<std::string> message_lines(const std::string& err) {
  std::vector<std::string> lines;
  std::istringstream in(err);
  for (std::string l; std::getline(in, l);)
    if (l.rfind("backend: ", 0) != 0 && l.rfind("infer  [", 0) != 0) lines.push_back(l);
  return lines;
}

// A corrupt video is one line of ours on stderr, not FFmpeg's and GStreamer's messages.
TEST_F(InferCli, CorruptVideoIsOneLineOfError) {
  std::mt19937 rng(5);
  std::vector<uint8_t> noise(5000);
  for (auto& v : noise) v = uint8_t(rng());
  const CliRun r = infer(write("noise.mp4", noise));
  expect_refused(r, "noise.mp4: cannot open the video");
  EXPECT_EQ(message_lines(r.err),
            std::vector<std::string>{"error: " + path("noise.mp4") + ": cannot open the video"})
      << r.err;
}

// A Motion JPEG AVI of these JPEG frames, its headers saying width x height, written as the
// RIFF layout is (a main header, one video stream of fourcc MJPG, the frames as 00dc chunks,
// an idx1 index); OpenCV's writer gives every frame one size and whole JPEGs.
std::vector<uint8_t> mjpeg_avi(const std::vector<std::vector<uint8_t>>& jpegs, uint32_t width,
                               uint32_t height) {
  const auto u32 = [](std::vector<uint8_t>& b, uint32_t v) {
    for (int i = 0; i < 4; ++i) b.push_back(uint8_t(v >> (8 * i)));
  };
  const auto tag = [](std::vector<uint8_t>& b, const char* t) { b.insert(b.end(), t, t + 4); };
  const auto chunk = [&](const char* id, const std::vector<uint8_t>& data) {
    std::vector<uint8_t> c;
    tag(c, id);
    u32(c, uint32_t(data.size()));
    c.insert(c.end(), data.begin(), data.end());
    if (data.size() % 2) c.push_back(0);
    return c;
  };
  const auto list = [&](const char* kind, const std::vector<uint8_t>& data) {
    std::vector<uint8_t> l;
    tag(l, kind);
    l.insert(l.end(), data.begin(), data.end());
    return chunk("LIST", l);
  };
  const uint32_t n = uint32_t(jpegs.size());
  std::vector<uint8_t> avih, strh, strf, movi, idx;
  for (uint32_t v : {100000u, 0u, 0u, 0x10u, n, 0u, 1u, 0u, width, height, 0u, 0u, 0u, 0u}) u32(avih, v);
  tag(strh, "vids");
  tag(strh, "MJPG");
  for (uint32_t v : {0u, 0u, 0u, 1u, 10u, 0u, n, 0u, 0xffffffffu, 0u, 0u, (height << 16) | width})
    u32(strh, v);
  for (uint32_t v : {40u, width, height}) u32(strf, v);
  u32(strf, 1u | (24u << 16));  // planes, bit count
  tag(strf, "MJPG");
  for (uint32_t v : {width * height * 3, 0u, 0u, 0u, 0u}) u32(strf, v);
  uint32_t offset = 4;
  for (const auto& j : jpegs) {
    const std::vector<uint8_t> c = chunk("00dc", j);
    movi.insert(movi.end(), c.begin(), c.end());
    tag(idx, "00dc");
    for (uint32_t v : {0x10u, offset, uint32_t(j.size())}) u32(idx, v);
    offset += uint32_t(c.size());
  }
  std::vector<uint8_t> strl = chunk("strh", strh), f = chunk("strf", strf);
  strl.insert(strl.end(), f.begin(), f.end());
  std::vector<uint8_t> hdrl = chunk("avih", avih), sl = list("strl", strl);
  hdrl.insert(hdrl.end(), sl.begin(), sl.end());
  std::vector<uint8_t> body;
  tag(body, "AVI ");
  for (const auto& part : {list("hdrl", hdrl), list("movi", movi), chunk("idx1", idx)})
    body.insert(body.end(), part.begin(), part.end());
  return chunk("RIFF", body);
}

std::vector<uint8_t> jpeg_of(const cv::Mat& bgr) {
  std::vector<uint8_t> b;
  EXPECT_TRUE(cv::imencode(".jpg", bgr, b));
  return b;
}

// A Motion JPEG stream whose frame size changes (a camera switching modes): OpenCV gave every
// frame the header's size, the smaller ones garbled into stripes, and one it could not scale a
// copy of the frame before, with exit 0. Each frame is now decoded as the JPEG it is, at its
// own size: a frame gives what the same JPEG as an image file gives.
TEST_F(InferCli, AMotionJpegVideoWhoseFrameSizeChangesGivesEachFrameAtItsSize) {
  cv::Mat big, small;
  cv::resize(cv::imread(kImage), big, {120, 76});
  cv::resize(big, small, {60, 38});
  const std::vector<uint8_t> b = jpeg_of(big), s = jpeg_of(small);
  write("clip.avi", mjpeg_avi({b, s, b}, 120, 76));
  write("small.jpg", s);
  const std::string args =
      " --model '" + kModel + "' --K 132,132,59.5,37.5 --K-size 120,76 --backend cpu --json";
  const CliRun r = run("infer '" + path("clip.avi") + "'" + args);
  ASSERT_EQ(r.rc, 0) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_EQ(j["images"].size(), 3u);
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(j["images"][i]["width"], i == 1 ? 60 : 120) << i;
    EXPECT_EQ(j["images"][i]["height"], i == 1 ? 38 : 76) << i;
  }
  const CliRun image = run("infer '" + path("small.jpg") + "'" + args);
  ASSERT_EQ(image.rc, 0) << image.err;
  EXPECT_EQ(j["images"][1]["hands"], nlohmann::json::parse(image.out)["hands"]);
  EXPECT_EQ(j["images"][0]["hands"], j["images"][2]["hands"]);
}

// A Motion JPEG clip with a rotation in its track header (QuickTime's jpeg): its frames,
// decoded by the engine, are turned as OpenCV turns those it decodes, clockwise by the angle:
// a frame gives what its JPEG, turned so and saved as an image, gives.
TEST_F(InferCli, AMotionJpegVideosRotationIsApplied) {
  if (!write_turned_clip("clip.mov", cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), "portrait.mov"))
    GTEST_SKIP() << "OpenCV writes no Motion JPEG QuickTime file here";
  cv::VideoCapture raw(path("portrait.mov"), cv::CAP_FFMPEG);
  ASSERT_TRUE(raw.set(cv::CAP_PROP_FORMAT, -1));
  ASSERT_EQ(raw.get(cv::CAP_PROP_ORIENTATION_META), 90.0);
  cv::Mat packet, upright;
  ASSERT_TRUE(raw.read(packet));
  cv::rotate(cv::imdecode(packet, cv::IMREAD_COLOR), upright, cv::ROTATE_90_CLOCKWISE);
  const std::string png = write_image("upright.png", upright);
  const std::string args = " --model '" + kModel + "' --K 129.8,129.8,37,58.5 --backend cpu --json";
  const CliRun r = run("infer '" + path("portrait.mov") + "'" + args),
               image = run("infer '" + png + "'" + args);
  ASSERT_EQ(r.rc, 0) << r.err;
  ASSERT_EQ(image.rc, 0) << image.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_EQ(j["images"].size(), 2u);
  ASSERT_GT(upright.rows, upright.cols);  // the landscape frame, stored as written, turned
  EXPECT_EQ(j["images"][0]["width"], upright.cols);
  EXPECT_EQ(j["images"][0]["height"], upright.rows);
  EXPECT_EQ(j["images"][0]["hands"], nlohmann::json::parse(image.out)["hands"]);
}

// A damaged Motion JPEG frame (a dropped USB packet) was concealed by FFmpeg, grey or smeared
// blocks run through the model with exit 0 and nothing said. It is refused as a damaged JPEG
// file is, with libjpeg's words and the frame's number, and the frames after it are read.
TEST_F(InferCli, ADamagedMotionJpegFrameIsRefusedAndTheNextFramesRead) {
  const std::vector<uint8_t> good = jpeg_of(cv::imread(kImage));
  std::vector<uint8_t> damaged = good;  // a stray restart marker mid-scan: the data after it lost
  damaged[good.size() / 2] = 0xff;
  damaged[good.size() / 2 + 1] = 0xd3;
  const std::vector<uint8_t> cut(good.begin(), good.begin() + long(good.size() * 2 / 3));
  write("clip.avi", mjpeg_avi({good, damaged, good, cut}, 118, 75));
  const CliRun r = infer(path("clip.avi"));
  EXPECT_EQ(r.rc, 2) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_EQ(j["images"].size(), 2u);
  EXPECT_EQ(j["images"][0]["image"], path("clip.avi") + "#0");
  EXPECT_EQ(j["images"][1]["image"], path("clip.avi") + "#2");
  EXPECT_EQ(j["images"][0]["hands"], j["images"][1]["hands"]);
  EXPECT_NE(r.err.find("error: " + path("clip.avi") + "#1: corrupt JPEG data (libjpeg: "), std::string::npos)
      << r.err;
  EXPECT_NE(r.err.find("error: " + path("clip.avi") + "#3: truncated JPEG (no end-of-image marker)"),
            std::string::npos)
      << r.err;
  EXPECT_NE(r.err.find("2 of 4 inputs failed"), std::string::npos) << r.err;
}

// Where the container has no codec tag (Matroska's V_MJPEG, or bare JPEG data), OpenCV reports
// the fourcc "mjpe"; such frames went to FFmpeg's decoder, which conceals damage: a damaged
// frame gave hands with exit 0. They are read as JPEG files, as an AVI's MJPG frames are.
TEST_F(InferCli, MotionJpegWithoutACodecTagIsReadAsJpegFrames) {
  std::vector<uint8_t> damaged = jpeg_of(cv::imread(kImage));
  damaged[damaged.size() / 2] = 0xff;  // a stray restart marker mid-scan
  damaged[damaged.size() / 2 + 1] = 0xd3;
  const CliRun r = infer(write("clip.mkv", damaged));
  EXPECT_EQ(r.rc, 2) << r.err;
  EXPECT_NE(r.err.find("error: " + path("clip.mkv") + "#0: corrupt JPEG data (libjpeg: "), std::string::npos)
      << r.err;
}

// A video whose header gives no frame count (a JPEG named .mp4 is a one-frame Motion
// JPEG to FFmpeg) showed "1/0" as its progress, and the note "1 frame read; the file
// declares 0". Its count is not known until it is read, and it declared none.
TEST_F(InferCli, AVideoThatDeclaresNoFrameCountIsCountedAsItIsRead) {
  const std::string clip = write("clip.mp4", jpeg_of(cv::imread(kImage)));
  const CliRun r = infer(clip + "' '" + kImage);
  ASSERT_EQ(r.rc, 0) << r.err;
  EXPECT_EQ(nlohmann::json::parse(r.out)["images"].size(), 2u) << r.out;
  EXPECT_NE(r.err.find("infer  [............................]  1/?  "), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("ETA ?\n"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("]  2/2  "), std::string::npos) << r.err;
  EXPECT_EQ(r.err.find("/0  "), std::string::npos) << r.err;
  EXPECT_EQ(r.err.find("declares"), std::string::npos) << r.err;
}

// A video that does not open, or opens with no frame that decodes, is one
// failed input, as an image that does not open is: the others are run.
TEST_F(InferCli, AVideoThatGivesNoFrameIsOneFailedInputAmongOthers) {
  std::vector<uint8_t> noise(5000);
  std::mt19937 rng(6);
  for (auto& v : noise) v = uint8_t(rng());
  const std::string none = write("none.avi", avi_of_no_frame(path("tmp.avi")));
  ASSERT_EQ(frames_decoded(none), 0) << "the case does not test what it says";
  const CliRun r = infer(kImage + "' '" + write("noise.mp4", noise) + "' '" + none + "' '" + kImage);
  EXPECT_EQ(r.rc, 2) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_EQ(j["images"].size(), 2u);
  for (const auto& im : j["images"]) {
    EXPECT_EQ(im["image"], kImage);
    EXPECT_EQ(im["hands"].size(), 3u);
  }
  EXPECT_EQ(message_lines(r.err),
            (std::vector<std::string>{"error: " + path("noise.mp4") + ": cannot open the video",
                                      "error: " + none + ": no frame of the video decodes",
                                      "2 of 4 inputs failed"}))
      << r.err;
}

// With one K per image and frame, a video takes one K for each frame that
// decodes, and none if it has none: the images after it keep their own.
TEST_F(InferCli, AVideoWithNoFrameTakesNoneOfThePerFrameIntrinsics) {
  const std::string none = write("none.avi", avi_of_no_frame(path("tmp.avi")));
  ASSERT_EQ(frames_decoded(none), 0) << "the case does not test what it says";
  std::ofstream(path("K.json")) << "[[[129.8, 0, 58.5], [0, 129.8, 37], [0, 0, 1]],"
                                   " [[150, 0, 50], [0, 150, 40], [0, 0, 1]]]";
  const std::string args = "--model '" + kModel + "' --backend cpu --json --K-json '" + path("K.json") + "'";
  const CliRun r = run("infer '" + none + "' '" + kImage + "' '" + kImage + "' " + args);
  EXPECT_EQ(r.rc, 2) << r.err;
  EXPECT_NE(r.err.find("1 of 3 inputs failed"), std::string::npos) << r.err;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  ASSERT_EQ(j["images"].size(), 2u);
  for (const auto& [i, K] :
       {std::pair<size_t, const char*>{0, "129.8,129.8,58.5,37"}, {1, "150,150,50,40"}}) {
    const CliRun alone = run("infer '" + kImage + "' --model '" + kModel + "' --backend cpu --json --K " + K);
    ASSERT_EQ(alone.rc, 0) << alone.err;
    EXPECT_EQ(j["images"][i]["hands"], nlohmann::json::parse(alone.out)["hands"]) << K;
  }
}

TEST_F(InferCli, MissingEmptyCorruptAndTruncatedImagesAreRefused) {
  expect_refused(infer(path("missing.jpg")), "missing.jpg");
  expect_refused(infer(write("empty.png", {})), "empty");
  std::mt19937 rng(3);
  std::vector<uint8_t> noise(3000);
  for (auto& v : noise) v = uint8_t(rng());
  expect_refused(infer(write("noise.jpg", noise)), "noise.jpg");
  std::vector<uint8_t> jpg;
  cv::imencode(".jpg", cv::imread(kImage), jpg);
  expect_refused(infer(write("cut.jpg", {jpg.begin(), jpg.begin() + long(jpg.size() / 2)})), "truncated");
  const std::vector<uint8_t> png = bytes_of(kImage);
  expect_refused(infer(write("cut.png", {png.begin(), png.begin() + long(png.size() / 2)})), "cut.png");
}

TEST_F(InferCli, SixteenBitGrayAndRgbaImagesAreConvertedAndSaid) {
  const cv::Mat bgr = cv::imread(kImage);
  cv::Mat gray, rgba, deep;
  cv::cvtColor(bgr, gray, cv::COLOR_BGR2GRAY);
  cv::cvtColor(bgr, rgba, cv::COLOR_BGR2BGRA);
  bgr.convertTo(deep, CV_16UC3, 257.0);
  const CliRun r16 = infer(write_image("deep.png", deep));
  ASSERT_EQ(r16.rc, 0) << r16.err;
  EXPECT_NE(r16.err.find("16-bit"), std::string::npos) << r16.err;
  // 16-bit samples v·257 scale back to the 8-bit image: the same hands (to
  // float rounding of the conversion).
  const nlohmann::json a = nlohmann::json::parse(r16.out)["hands"], b = nlohmann::json::parse(infer(kImage).out)["hands"];
  ASSERT_EQ(a.size(), b.size());
  for (size_t k = 0; k < a.size(); ++k)
    for (int j = 0; j < 21; ++j)
      for (int x = 0; x < 2; ++x)
        EXPECT_NEAR(a[k]["joints_2d"][j][x].get<double>(), b[k]["joints_2d"][j][x].get<double>(), 0.01);
  for (const auto& [name, m] : {std::pair<std::string, cv::Mat>{"gray.png", gray}, {"rgba.png", rgba}}) {
    const CliRun r = infer(write_image(name, m));
    ASSERT_EQ(r.rc, 0) << name << ": " << r.err;
    EXPECT_NE(r.err.find("note:"), std::string::npos) << r.err;
    EXPECT_EQ(nlohmann::json::parse(r.out)["hands"].size(), 3u) << name;
  }
}

// With several inputs, --json prints each image's result as soon as it is done:
// here the first one while the run waits for the second image, which a pipe
// delivers only afterwards. Before, every result was held (~50 KB a frame) and
// printed at the end: a long video's run grew without bound. The document is
// the bytes json_io::text gives it, as before.
TEST_F(InferCli, JsonOfManyImagesIsPrintedAsEachIsDone) {
  const std::string fifo = path("later.png");
  ASSERT_EQ(mkfifo(fifo.c_str(), 0600), 0) << std::strerror(errno);
  const std::string cmd = std::string("'") + SCALEHP_CLI + "' infer '" + kImage + "' '" + fifo +
                          "' --model '" + kModel + "' " + kK + " --backend cpu --json 2>/dev/null";
  FILE* p = popen(cmd.c_str(), "r");
  ASSERT_NE(p, nullptr);
  std::string out;
  auto read_some = [&](int timeout_ms) {  // false at the end or on timeout
    pollfd pfd{fileno(p), POLLIN, 0};
    if (poll(&pfd, 1, timeout_ms) <= 0) return false;
    char buf[4096];
    const ssize_t n = ::read(fileno(p), buf, sizeof buf);
    if (n <= 0) return false;
    out.append(buf, size_t(n));
    return true;
  };
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(60);
  while (out.find("\n  }") == std::string::npos && std::chrono::steady_clock::now() < deadline)
    read_some(1000);
  EXPECT_NE(out.find("\n  }"), std::string::npos)
      << "the first image's result was not printed before the second "
         "image came: "
      << out;
  {
    const std::string image = slurp(kImage);
    std::ofstream(fifo, std::ios::binary).write(image.data(), long(image.size()));  // now the second image
  }
  while (read_some(60000)) {
  }
  EXPECT_EQ(pclose(p), 0);
  const nlohmann::json j = nlohmann::json::parse(out);
  ASSERT_EQ(j["images"].size(), 2u);
  EXPECT_EQ(j["images"][0]["hands"], j["images"][1]["hands"]);
  EXPECT_EQ(out, json_io::text(j, 1) + "\n");
}

// Several images to a full disk (/dev/full), as JSON or as the table, stop at
// the first image's result, with one line that says why, exit 1. Before, the
// run went on to its last image (for a long video, its last frame) and only
// then failed.
TEST_F(InferCli, OutputToAFullDiskStopsAtTheFirstImage) {
  if (!fs::exists("/dev/full")) GTEST_SKIP() << "no /dev/full";
  for (const char* json : {"--json", ""}) {
    const std::string err = path("stderr");
    const std::string cmd = std::string("'") + SCALEHP_CLI + "' infer '" + kImage + "' '" + kImage + "' '" +
                            kImage + "' --model '" + kModel + "' " + kK + " --backend cpu " + json +
                            " > /dev/full 2> '" + err + "'";
    const int status = std::system(cmd.c_str());
    ASSERT_TRUE(WIFEXITED(status));
    EXPECT_EQ(WEXITSTATUS(status), 1) << json;
    const std::string said = slurp(err);
    const std::string line =
        "scalehp infer: error: could not write standard output: No space left on device\n";
    EXPECT_NE(said.find(line), std::string::npos) << json << ": " << said;
    EXPECT_EQ(said.find(line), said.rfind(line)) << json << ": said twice: " << said;
    EXPECT_EQ(said.find("3/3"), std::string::npos) << json << ": went on to the last image: " << said;
  }
  // One image's JSON (~10 KB) is printed in one printf at the end: it filled stdio's 4-KiB
  // buffer inside printf, so the failure showed only as "a write to it failed".
  const std::string err = path("stderr");
  const std::string cmd = std::string("'") + SCALEHP_CLI + "' infer '" + kImage + "' --model '" + kModel +
                          "' " + kK + " --backend cpu --json > /dev/full 2> '" + err + "'";
  const int status = std::system(cmd.c_str());
  ASSERT_TRUE(WIFEXITED(status));
  EXPECT_EQ(WEXITSTATUS(status), 1);
  EXPECT_NE(
      slurp(err).find("scalehp infer: error: could not write standard output: No space left on device\n"),
      std::string::npos)
      << slurp(err);
}

// Ctrl-C or SIGTERM during a long run (a directory, a video) killed it mid-write: its
// {"images": [...]} was cut, not JSON, and whatever read it lost every image. The run now
// finishes the image in hand, closes the JSON and exits 128 + the signal, saying how far it
// got; a signal ignored by whoever started it stays ignored.
TEST_F(InferCli, ASignalStopsALongRunWithItsJsonClosed) {
  const std::string dir = path("many");
  fs::create_directories(dir);
  for (int i = 0; i < 400; ++i) fs::copy_file(kImage, dir + "/" + std::to_string(1000 + i) + ".png");
  for (const int sig : {SIGINT, SIGTERM}) {
    const std::string out = path("out.json"), err = path("err.txt");
    fs::remove(out);
    const pid_t child = ::fork();
    ASSERT_GE(child, 0);
    if (child == 0) {
      ::signal(SIGINT, SIG_DFL);  // as a terminal's foreground job has it
      ::freopen(out.c_str(), "w", stdout);
      ::freopen(err.c_str(), "w", stderr);
      ::execl(SCALEHP_CLI, SCALEHP_CLI, "infer", dir.c_str(), "--model", kModel.c_str(), "--K",
              "129.8,129.8,58.5,37", "--backend", "cpu", "--json", static_cast<char*>(nullptr));
      ::_exit(127);
    }
    // Signalled once its first images are out.
    for (int tries = 0; tries < 6000 && slurp(out).find("\"image\"") == std::string::npos; ++tries)
      ::usleep(10000);
    ::kill(child, sig);
    int status = 0;
    ASSERT_EQ(::waitpid(child, &status, 0), child);
    ASSERT_TRUE(WIFEXITED(status)) << "killed by signal " << (WIFSIGNALED(status) ? WTERMSIG(status) : 0);
    EXPECT_EQ(WEXITSTATUS(status), 128 + sig);
    const nlohmann::json j = nlohmann::json::parse(slurp(out));  // whole JSON
    const size_t done = j.at("images").size();
    EXPECT_GE(done, 1u);
    EXPECT_LT(done, 400u) << "it did not stop";
    const std::string said = slurp(err);
    EXPECT_NE(said.find(std::string("scalehp infer: ") + (sig == SIGINT ? "Ctrl-C" : "SIGTERM") +
                        ": stopped after " + std::to_string(done) +
                        " of 400 images and frames; the JSON printed holds them, closed\n"),
              std::string::npos)
        << said;
  }
  // Ignored by whoever started it (a shell's background job): the run goes on to its end.
  const std::string cmd = "'" + std::string(SCALEHP_CLI) + "' infer '" + dir + "' --model '" + kModel + "' " +
                          kK + " --backend cpu --json > '" + path("bg.json") +
                          "' 2> /dev/null & pid=$!; sleep 0.3; " + "kill -INT $pid 2> /dev/null; wait $pid";
  const int status = std::system(cmd.c_str());
  ASSERT_TRUE(WIFEXITED(status));
  EXPECT_EQ(WEXITSTATUS(status), 0);
  EXPECT_EQ(nlohmann::json::parse(slurp(path("bg.json"))).at("images").size(), 400u);
}

// A signal while the run waits for an input that does not come (a FIFO nobody writes, a pipe
// on standard input, a stalled network mount) was only noted, to be acted on after an image
// that never came: `timeout` and systemd send SIGTERM once, and the run went on waiting. It
// now ends the run at once, with the JSON printed so far closed and the usual line.
TEST_F(InferCli, ASignalStopsARunWaitingForAnInputThatNeverComes) {
  const std::string fifo = path("wait.png");
  ASSERT_EQ(::mkfifo(fifo.c_str(), 0600), 0);
  struct Case {
    std::vector<std::string> inputs;
    int sig;
    size_t done;
  };
  for (const Case& c :
       {Case{{kImage, fifo}, SIGTERM, 1}, Case{{kImage, fifo}, SIGINT, 1}, Case{{fifo}, SIGTERM, 0}}) {
    const std::string out = path("out.json"), err = path("err.txt");
    const pid_t child = ::fork();
    ASSERT_GE(child, 0);
    if (child == 0) {
      ::signal(SIGINT, SIG_DFL);
      ::freopen(out.c_str(), "w", stdout);
      ::freopen(err.c_str(), "w", stderr);
      std::vector<const char*> argv = {SCALEHP_CLI, "infer"};
      for (const std::string& in : c.inputs) argv.push_back(in.c_str());
      for (const char* a :
           {"--model", kModel.c_str(), "--K", "129.8,129.8,58.5,37", "--backend", "cpu", "--json"})
        argv.push_back(a);
      argv.push_back(nullptr);
      ::execv(SCALEHP_CLI, const_cast<char* const*>(argv.data()));
      ::_exit(127);
    }
    // Signalled once its first image is out, or, with none, once it is well into the wait.
    for (int tries = 0; tries < 6000 && (c.done ? slurp(out).find("\"image\"") == std::string::npos
                                                : slurp(err).find("backend:") == std::string::npos);
         ++tries)
      ::usleep(10000);
    ::usleep(200000);
    ::kill(child, c.sig);
    int status = 0;
    pid_t got = 0;
    for (int tries = 0; tries < 1000 && (got = ::waitpid(child, &status, WNOHANG)) == 0; ++tries)
      ::usleep(10000);
    if (got == 0) {
      ::kill(child, SIGKILL);
      ::waitpid(child, &status, 0);
      FAIL() << "still waiting for " << c.inputs.back() << " 10 s after the signal";
    }
    ASSERT_TRUE(WIFEXITED(status)) << "killed by signal " << (WIFSIGNALED(status) ? WTERMSIG(status) : 0);
    EXPECT_EQ(WEXITSTATUS(status), 128 + c.sig);
    const std::string said = slurp(err);
    const std::string line = std::string("scalehp infer: ") + (c.sig == SIGINT ? "Ctrl-C" : "SIGTERM") +
                             ": stopped after " + std::to_string(c.done) + " of " +
                             std::to_string(c.inputs.size()) + " images and frames";
    if (c.done) {
      EXPECT_EQ(nlohmann::json::parse(slurp(out)).at("images").size(), c.done);  // whole JSON
      EXPECT_NE(said.find(line + "; the JSON printed holds them, closed\n"), std::string::npos) << said;
    } else {
      EXPECT_EQ(slurp(out), "");  // one image's object is printed at its end: none begun
      EXPECT_NE(said.find(line + "\n"), std::string::npos) << said;
    }
  }
}

// OpenCV's imgcodecs brings GDAL and ~110 libraries more: linked into the engine, resolving
// them was ~90 ms of every start of every command (`scalehp --version`: 0.11 s). It is a
// module now, loaded for the formats only it decodes: not for --version, nor for a PNG or
// JPEG run that writes its --out pictures, and for a BMP, which then decodes as before.
TEST_F(InferCli, OpenCvsImageCodecsLoadOnlyForTheFormatsThatNeedThem) {
  const auto loads_imgcodecs = [&](const std::string& args, const std::string& say) {
    const CliRun r = run(args, "LD_DEBUG=files");
    EXPECT_EQ(r.rc, 0) << args << ": " << r.err;
    EXPECT_NE(r.out.find(say), std::string::npos) << args << ": " << r.out;
    return r.err.find("file=libopencv_imgcodecs") != std::string::npos;
  };
  EXPECT_FALSE(loads_imgcodecs("--version", "scalehp "));
  const std::string common = " --model '" + kModel + "' " + kK + " --backend cpu";
  EXPECT_FALSE(
      loads_imgcodecs("infer '" + kImage + "'" + common + " --out '" + path("out") + "'", "3 hands"));
  EXPECT_TRUE(fs::exists(path("out/image_overlay.png")));
  cv::Mat bgr = cv::imread(kImage, cv::IMREAD_COLOR);
  ASSERT_TRUE(cv::imwrite(path("image.jpg"), bgr, {cv::IMWRITE_JPEG_QUALITY, 95}));
  ASSERT_TRUE(cv::imwrite(path("image.bmp"), bgr));
  EXPECT_FALSE(loads_imgcodecs("infer '" + path("image.jpg") + "'" + common, "hand"));
  EXPECT_TRUE(loads_imgcodecs("infer '" + path("image.bmp") + "'" + common, "3 hands"));
}

// Names from a directory are printed terminal-safe (terminal_text): a newline
// or an escape sequence in a file name neither splits a line of the table or of
// an error nor reaches the terminal as a command; UTF-8 names stay as they are.
TEST_F(InferCli, NamesArePrintedWithTheirControlCharactersEscaped) {
  const std::string dir = path("names");
  fs::create_directories(dir);
  fs::copy_file(kImage, dir + "/a\x1b[2J\nM\xc3\xbcller.png");
  std::ofstream(dir + "/b\x1b]0;title\x07.png") << "not an image";
  const CliRun r = run("infer '" + dir + "' --model '" + kModel + "' " + kK + " --backend cpu");
  EXPECT_EQ(r.rc, 2) << r.err;
  EXPECT_NE(r.out.find(dir + "/a\\x1b[2J\\x0aM\xc3\xbcller.png (118x75): 3 hands\n"), std::string::npos)
      << r.out;
  EXPECT_NE(r.err.find("error: " + dir + "/b\\x1b]0;title\\x07.png: not an image OpenCV can decode"),
            std::string::npos)
      << r.err;
  for (const std::string& text : {r.out, r.err}) EXPECT_EQ(text.find('\x1b'), std::string::npos) << text;
}

TEST_F(InferCli, HugeImagesAreRefusedBeforeDecoding) {
  // A PNG header that claims 20000 x 20000 pixels (a real one would be 1.2 GB decoded).
  std::vector<uint8_t> png = bytes_of(kImage);
  for (int i : {16, 20}) png[size_t(i)] = 0, png[size_t(i + 1)] = 0, png[size_t(i + 2)] = 0x4e, png[size_t(i + 3)] = 0x20;
  expect_refused(infer(write("huge.png", png)), "20000x20000");
}

// --K-size: K given for a calibration at another resolution is scaled to each
// image of the same aspect (pixel-centre convention), and refused for another.
// On the bundled model and sample, whose solves are not degenerate, so that K
// shows in the joints.
TEST_F(InferCli, KSizeScalesKToImagesOfTheSameAspect) {
  const std::string models = std::string(SCALEHP_SOURCE_DIR) + "/models/";
  const std::string image = models + "samples/two_hands.jpg";  // 512x410
  const std::string args = "--model '" + models + "scalehp-small.safetensors' --backend cpu --json";
  const CliRun direct = run("infer '" + image + "' --K 408.0603,416.1958,269.9066,205.2437 " + args);
  ASSERT_EQ(direct.rc, 0) << direct.err;
  // The same K at 2x (1024x820): f doubled, c = (c + 0.5)·2 − 0.5.
  const std::string K2 = "--K 816.1206,832.3916,540.3132,410.9874";
  const CliRun scaled = run("infer '" + image + "' " + K2 + " --K-size 1024,820 " + args);
  ASSERT_EQ(scaled.rc, 0) << scaled.err;
  EXPECT_NE(scaled.err.find("note: K scaled from 1024x820 to 512x410"), std::string::npos) << scaled.err;
  const nlohmann::json a = nlohmann::json::parse(direct.out)["hands"],
                       b = nlohmann::json::parse(scaled.out)["hands"];
  ASSERT_EQ(a.size(), 2u);
  ASSERT_EQ(b.size(), 2u);
  for (size_t h = 0; h < 2; ++h) {
    ASSERT_TRUE(a[h]["joints_cam"].is_array());
    for (size_t j = 0; j < 21; ++j)
      for (size_t k = 0; k < 3; ++k)
        EXPECT_NEAR(a[h]["joints_cam"][j][k].get<double>(), b[h]["joints_cam"][j][k].get<double>(), 1e-9);
  }
  // Unscaled, the 2x K puts the hands elsewhere: the test sees the scaling.
  const CliRun unscaled = run("infer '" + image + "' " + K2 + " " + args);
  ASSERT_EQ(unscaled.rc, 0) << unscaled.err;
  EXPECT_GT(std::abs(nlohmann::json::parse(unscaled.out)["hands"][0]["root_cam"][2].get<double>() -
                     a[0]["root_cam"][2].get<double>()),
            0.1);
  expect_refused(
      run("infer '" + image + "' " + K2 + " --K-size 1024,768 " + args),
      "K is for 1024x768 (aspect 1.333) and the image is 512x410 (aspect 1.249): not a scaled copy");
  for (const char* bad : {"354", "354,0", "a,b", "354,225,1", "-354,225"})
    expect_refused(run("infer '" + kImage + "' " + kK + " --K-size '" + bad + "' " + args),
                   "--K-size must be W,H");
}

TEST_F(InferCli, AbsurdIntrinsicsAreRefused) {
  for (const char* K : {"0,129.8,58.5,37", "-5,129.8,58.5,37", "nan,129.8,58.5,37", "129.8,129.8,inf,37",
                        "129.8,129.8,58.5", "a,b,c,d", "129.8,129.8,1e9,37"}) {
    const CliRun r = run("infer '" + kImage + "' --model '" + kModel + "' --K " + K + " --backend cpu --json");
    EXPECT_EQ(r.rc, 2) << K << ": " << r.err;
    EXPECT_NE(r.err.find("K"), std::string::npos) << K << ": " << r.err;
  }
  std::ofstream(path("K.json")) << "[[0,0,1],[0,1,1],[0,0,1]]";
  const CliRun r = run("infer '" + kImage + "' --model '" + kModel + "' --K-json '" + path("K.json") + "' --backend cpu");
  expect_refused(r, "K.json");
  // Well-formed but absurd for the image: the error names the image and the file the K came from.
  std::ofstream(path("far.json")) << "[[1e6,0,58.5],[0,1e6,37],[0,0,1]]";
  const CliRun far = run("infer '" + kImage + "' --model '" + kModel + "' --K-json '" + path("far.json") + "' --backend cpu");
  EXPECT_EQ(far.rc, 2);
  EXPECT_NE(far.err.find(kImage + ": " + path("far.json") + ": focal length fx = 1e+06 px is absurd"), std::string::npos)
      << far.err;
  // A matrix of the wrong size is one K of the wrong size, not a list of Ks whose first is
  // a number ("[0][0]: expected 3 numbers, got number").
  std::ofstream(path("K23.json")) << "[[129.8,0,58.5],[0,129.8,37]]";
  expect_refused(run("infer '" + kImage + "' --model '" + kModel + "' --K-json '" + path("K23.json") +
                     "' --backend cpu"),
                 path("K23.json") + ": expected 3 rows of 3 numbers, got 2");
  // A matrix with a number written as a string is one K with a bad entry, named as such.
  std::ofstream(path("Kstr.json")) << "[[\"129.8\",0,58.5],[0,129.8,37],[0,0,1]]";
  expect_refused(run("infer '" + kImage + "' --model '" + kModel + "' --K-json '" + path("Kstr.json") +
                     "' --backend cpu"),
                 path("Kstr.json") + ": [0][0]: expected a number, got string");
}

TEST_F(InferCli, CorruptTruncatedAndMismatchedModelsAreRefusedByName) {
  const std::vector<uint8_t> m = bytes_of(kModel);
  expect_refused(infer(kImage, "", write("cut.safetensors", {m.begin(), m.begin() + long(m.size() - 100)})),
                 "cut.safetensors");
  expect_refused(infer(kImage, "", write("zero.safetensors", {})), "zero.safetensors");
  std::vector<uint8_t> garbage = m;
  for (size_t i = 8; i < 40; ++i) garbage[i] = '#';
  expect_refused(infer(kImage, "", write("garbage.safetensors", garbage)), "garbage.safetensors");
  // Mismatched config: a hidden size the tensors do not have.
  rewrite_model(kModel, path("wide.safetensors"), [](nlohmann::json& h) {
    edit_config(h, [](nlohmann::json& c) { c["hidden_dim"] = 64; });
  });
  expect_refused(infer(kImage, "", path("wide.safetensors")), "has shape");
  // A missing tensor, named.
  rewrite_model(kModel, path("less.safetensors"), [](nlohmann::json& h) { h.erase("transformer.decoder.norm.bias"); });
  expect_refused(infer(kImage, "", path("less.safetensors")), "transformer.decoder.norm.bias");
  // A config field out of range, named.
  rewrite_model(kModel, path("badcfg.safetensors"), [](nlohmann::json& h) {
    edit_config(h, [](nlohmann::json& c) { c["hand"]["scale_token"] = "sideways"; });
  });
  expect_refused(infer(kImage, "", path("badcfg.safetensors")), "hand.scale_token");
}

TEST_F(InferCli, NoHandsIsAnEmptyListAndExitZero) {
  // Zeroing the decoder's final norm makes every query's logits 0 (score 0.5),
  // below a 0.6 threshold: a model that sees no hands anywhere.
  rewrite_model(kModel, path("blind.safetensors"),
                [](nlohmann::json& h) { edit_config(h, [](nlohmann::json& c) { c["box_threshold"] = 0.6; }); },
                {"transformer.decoder.norm.weight", "transformer.decoder.norm.bias"});
  const CliRun r = infer(kImage, "", path("blind.safetensors"));
  ASSERT_EQ(r.rc, 0) << r.err;
  EXPECT_EQ(nlohmann::json::parse(r.out)["hands"], nlohmann::json::array());
}

TEST_F(InferCli, NoVulkanDeviceFallsBackOrSaysSo) {
  // No ICD: the loader finds no Vulkan device at all.
  const std::string env = "VK_ICD_FILENAMES=/nonexistent.json VK_DRIVER_FILES=/nonexistent.json";
  const std::string args = "infer '" + kImage + "' --model '" + kModel + "' " + kK + " --json";
  const CliRun a = run(args + " --backend auto", env);
  ASSERT_EQ(a.rc, 0) << a.err;
  EXPECT_NE(a.err.find("no Vulkan device"), std::string::npos) << a.err;
  EXPECT_NE(a.err.find("cpu"), std::string::npos) << a.err;
  expect_refused(run(args + " --backend vulkan", env), "no Vulkan device");
  // parity has no CPU-only run to point to (it said "run with --backend cpu", which it refuses)
  const CliRun parity = run("parity --image '" + kImage + "' --model '" + kModel + "' " + kK, env);
  EXPECT_EQ(parity.rc, 2) << parity.err;
  EXPECT_EQ(
      parity.err,
      "scalehp parity: no Vulkan device (no Vulkan driver found: install 'mesa-vulkan-drivers' (lavapipe) or "
      "your GPU's driver): parity compares the Vulkan backend's tensors with the CPU backend's, and needs "
      "one\n");
}

TEST_F(InferCli, AutoTakesTheCpuBackendOverLlvmpipe) {
  const CliRun r = run("infer '" + kImage + "' --model '" + kModel + "' " + kK + " --json --backend auto");
  ASSERT_EQ(r.rc, 0) << r.err;
  bool gpu = false;
  for (const DeviceInfo& d : list_devices()) gpu = gpu || d.type != "cpu";
  EXPECT_NE(r.err.find(gpu ? "backend: vulkan" : "backend: cpu"), std::string::npos) << r.err;
}

// A device asked for, by --device or by SCALEHP_DEVICE, is taken under auto as
// well, a CPU implementation too, and one that does not exist is refused
// (SCALEHP_DEVICE was passed over under auto, whatever it named).
TEST_F(InferCli, AutoTakesTheDeviceAskedForByOptionOrEnvironment) {
  const std::vector<DeviceInfo> devices = list_devices();
  if (devices.empty()) GTEST_SKIP() << "no Vulkan device";
  const std::string name = devices[0].name.substr(0, 4);
  const std::string args = "infer '" + kImage + "' --model '" + kModel + "' " + kK + " --json --backend auto";
  const CliRun by_option = run(args + " --device '" + name + "'");
  const CliRun by_env = run(args, "SCALEHP_DEVICE='" + name + "'");
  for (const CliRun& r : {by_option, by_env}) {
    ASSERT_EQ(r.rc, 0) << r.err;
    EXPECT_NE(r.err.find("backend: vulkan (" + devices[0].name), std::string::npos) << r.err;
  }
  EXPECT_NE(by_env.err.find("SCALEHP_DEVICE='" + name + "' asked for"), std::string::npos) << by_env.err;
  EXPECT_EQ(nlohmann::json::parse(by_option.out), nlohmann::json::parse(by_env.out));
  expect_refused(run(args, "SCALEHP_DEVICE=no-such-device"),
                 "no Vulkan device's name contains 'no-such-device'");
}

// With the validation layer on, every message is printed as it comes and fails
// the run. Best-practices checks, turned on through the layer's environment,
// warn about this program's deliberate choices (one allocation per arena, a
// debugging extension), which makes a run that the layer has something to say
// about.
TEST_F(InferCli, ValidationMessagesArePrintedAndFailTheRun) {
  const std::string args = "infer '" + kImage + "' --model '" + kModel + "' " + kK + " --json --backend vulkan";
  const CliRun clean = run(args, "SCALEHP_VALIDATION=1");
  ASSERT_EQ(clean.rc, 0) << clean.err;
  EXPECT_EQ(clean.err.find("Vulkan validation"), std::string::npos) << clean.err;
  const CliRun r =
      run(args, "SCALEHP_VALIDATION=1 VK_LAYER_ENABLES=VK_VALIDATION_FEATURE_ENABLE_BEST_PRACTICES_EXT");
  EXPECT_EQ(r.rc, 1) << r.err;
  EXPECT_NE(r.err.find("scalehp infer: Vulkan validation warning: "), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("scalehp infer: error: the validation layer printed "), std::string::npos) << r.err;
  EXPECT_FALSE(nlohmann::json::parse(r.out)["hands"].empty()) << "the run itself is done";
}

// --out files are written whole or not at all: a write that fails midway (here the file-size
// limit, as a full disk would) is an error naming the file and the system's reason, and leaves
// the previous file of that name as it was, with no temporary beside it.
TEST_F(InferCli, AnOutputFileThatCannotBeWrittenWholeLeavesThePreviousOne) {
  fs::create_directories(path("out"));
  std::ofstream(path("out/image_metric.png")) << "the previous run's file";
  // The overlay (about 15 KB) and stdout's table fit under 20000 bytes, the metric views
  // (about 45 KB) do not. The limit and the ignored SIGXFSZ pass to the child processes.
  struct rlimit before {};
  ASSERT_EQ(getrlimit(RLIMIT_FSIZE, &before), 0);
  struct rlimit limited = before;
  limited.rlim_cur = 20000;
  auto* previous_handler = std::signal(SIGXFSZ, SIG_IGN);
  ASSERT_EQ(setrlimit(RLIMIT_FSIZE, &limited), 0);
  const CliRun r = run("infer '" + kImage + "' --model '" + kModel + "' " + kK + " --backend cpu --out '" +
                       path("out") + "'");
  setrlimit(RLIMIT_FSIZE, &before);
  std::signal(SIGXFSZ, previous_handler);
  EXPECT_EQ(r.rc, 1) << r.err;
  EXPECT_NE(r.err.find("cannot write " + path("out") + "/image_metric.png: File too large"),
            std::string::npos)
      << r.err;
  EXPECT_EQ(slurp(path("out/image_metric.png")), "the previous run's file");
  std::vector<std::string> left;
  for (const auto& e : fs::directory_iterator(path("out"))) left.push_back(e.path().filename().string());
  std::sort(left.begin(), left.end());
  EXPECT_EQ(left, (std::vector<std::string>{"image_metric.png", "image_overlay.png"}));
  EXPECT_TRUE(cv::imread(path("out/image_overlay.png")).cols > 0) << "the overlay, written before, is whole";
}

}  // namespace
}  // namespace scalehp
