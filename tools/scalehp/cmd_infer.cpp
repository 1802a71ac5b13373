// `scalehp infer`: SPEC §1 on images, directories of images and video files.
#include <signal.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cmath>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <set>

#include "command.h"
#include "error.h"
#include "file_bytes.h"
#include "hand_json.h"
#include "image.h"
#include "model_cli.h"
#include "progress.h"
#include "render.h"
#include "video.h"

namespace scalehp::cli {
namespace {

namespace fs = std::filesystem;

const char kHelp[] =
    "usage: scalehp infer IMAGE|DIR|VIDEO... (--K fx,fy,cx,cy | --K-json FILE) [--K-size W,H]\n"
    "                     [--model FILE] [--out DIR] [--backend vulkan|cpu|auto] [--device D]\n"
    "                     [--json]\n\n"
    "Detects every hand and prints its SPEC §1 result: score, box, joints_2d (pixels), joints_rel\n"
    "(unit scale), scale (m), root_cam and joints_cam (m, camera frame), degenerate. K is the\n"
    "camera's intrinsics in the pixels of the image as shown (its EXIF orientation applied, and\n"
    "a video's rotation: a phone's portrait clip is read upright);\n"
    "--K-json takes a 3x3 matrix or a list of them (one per image). --K-size W,H says K is for\n"
    "W x H pixels (a calibration at full resolution): it is scaled to each image of the same\n"
    "aspect, and an image of another aspect is refused. Directories' images (every extension\n"
    "OpenCV reads) and videos are read in name order; hidden files (.NAME), what is no file (a\n"
    "broken link, a FIFO), subdirectories and files of other kinds are left out and counted.\n"
    "Video files (OpenCV: known by their extension, else by their bytes) are read frame by frame,\n"
    "every frame that decodes, whatever count the file declares (a list of K goes by the frames\n"
    "counted; a FIFO's cannot be). A Motion JPEG frame is decoded as a JPEG file is: a damaged\n"
    "one is reported and the next read. IMAGE - is standard input, and so is --model -.\n"
    "--out DIR also writes per image NAME_overlay.png (boxes, skeletons, scale and depth),\n"
    "NAME_metric.png (front, side and top views in millimetres) and NAME.json; inputs that share\n"
    "a NAME take NAME-2, NAME-3, ..., as does an image named as a video's frame (VIDEO_000000).\n"
    "Without --model, the file SCALEHP_MODEL names is used, else the bundled model. --backend\n"
    "auto (default) takes a GPU when there is one, else the CPU backend. Bad inputs are\n"
    "reported and skipped; the exit code is then 2.\n"
    "--json prints one image file's result as an object; more images, a directory or a video as\n"
    "{\"images\": [...]}, each image's result printed as soon as it is done, and closed if an error\n"
    "ends the run. Ctrl-C or SIGTERM stops the run after the image in hand (at once while an\n"
    "input is read: a pipe may never send it), with that JSON closed (exit 130 or 143).\n";

// {"images": [...]}, in the bytes json_io::text gives it, printed (and flushed) an image at
// a time as each is done: a long video's results are not all held until the end (nlohmann's
// objects take ~50 KB a frame), and a reader has each image as soon as it is done.
class ImagesJson {
 public:
  void add(const nlohmann::json& image) {
    std::string text = "  ";  // the array's elements: indented two under the document's one
    for (const char c : json_io::text(image, 1)) {
      text += c;
      if (c == '\n') text += "  ";
    }
    std::fputs(started_ ? ",\n" : "{\n \"images\": [\n", stdout);
    std::fputs(text.c_str(), stdout);
    started_ = true;
    flush_stdout();
  }
  void finish() { std::fputs(started_ ? kClose : "{\n \"images\": []\n}\n", stdout); }
  static constexpr const char* kClose = "\n ]\n}\n";
  bool started() const { return started_; }

 private:
  bool started_ = false;
};

// Closes what `images` printed where an error ends the run before dismiss() (a full disk under
// --out), so that standard output still holds one well-formed JSON document.
class CloseOnError {
 public:
  CloseOnError(ImagesJson& images, bool armed) : images_(images), armed_(armed) {}
  ~CloseOnError() {
    if (!armed_ || !images_.started()) return;
    images_.finish();
    try {  // where standard output itself failed, the error in hand says so, once
      flush_stdout();
    } catch (const Error&) {
    }
  }
  CloseOnError(const CloseOnError&) = delete;
  CloseOnError& operator=(const CloseOnError&) = delete;
  void dismiss() { armed_ = false; }

 private:
  ImagesJson& images_;
  bool armed_;
};

// --K-size "W,H" (or "WxH"): the image size the intrinsics were given for.
std::pair<int, int> parse_K_size(const std::string& text) {
  const size_t sep = text.find_first_of(",x");
  const auto bad = [&] {
    return InputError("--K-size must be W,H (two whole numbers of pixels, 1 to 1000000), got '" + text + "'");
  };
  if (sep == std::string::npos) throw bad();
  long wh[2];
  const std::string parts[2] = {text.substr(0, sep), text.substr(sep + 1)};
  for (int i = 0; i < 2; ++i) {  // ASCII digits, spaces or tabs around them (ref.py's parse_K_size)
    const std::string p = trim_blanks(parts[i]);
    if (p.empty() || p.size() > 7 ||
        !std::all_of(p.begin(), p.end(), [](char c) { return c >= '0' && c <= '9'; }))
      throw bad();
    wh[i] = std::stol(p);
    if (wh[i] < 1 || wh[i] > 1000000) throw bad();
  }
  return {int(wh[0]), int(wh[1])};
}

// K, given for a calibration of size `at`, for a width x height image: scaled
// under the pixel-centre convention where the aspects agree (to 1%, the
// rounding of a downscale), refused where they do not (a crop, or a portrait
// image of a landscape calibration: its K is another K).
// A video's frame (`frame`) is turned by the video's rotation, not by EXIF; the
// words for an image are ref.py's too.
Intrinsics<double> K_for_size(const Intrinsics<double>& K, std::pair<int, int> at, int width, int height,
                              const std::string& label, bool frame) {
  if (at.first == width && at.second == height) return K;
  const double want = double(at.first) / at.second, got = double(width) / height;
  if (std::abs(got / want - 1) > 0.01) {
    char msg[360];
    std::snprintf(
        msg, sizeof msg,
        "K is for %dx%d (aspect %.3f) and the %s is %dx%d (aspect %.3f): not a scaled copy (cropped, "
        "or turned by %s?), so K cannot be scaled to it; give its own K",
        at.first, at.second, want, frame ? "frame" : "image", width, height, got,
        frame ? "the video's rotation: a portrait clip of a landscape calibration" : "its EXIF orientation");
    throw InputError(label + ": " + msg);
  }
  return resize_intrinsics(K, double(width) / at.first, double(height) / at.second);
}

bool has_ext(const fs::path& p, std::initializer_list<const char*> exts) {
  std::string e = p.extension().string();
  std::transform(e.begin(), e.end(), e.begin(), [](unsigned char c) { return char(std::tolower(c)); });
  for (const char* x : exts)
    if (e == x) return true;
  return false;
}
bool is_image(const fs::path& p) {
  // Every name OpenCV's imread knows, the other names browsers save JPEG under (imread goes
  // by the bytes), and the photos it cannot read, so that those are reported rather than
  // passed over.
  return has_ext(p, {".jpg",  ".jpeg", ".jpe", ".jfif", ".pjpeg", ".pjp",  ".png",  ".bmp", ".dib", ".tif",
                     ".tiff", ".webp", ".ppm", ".pgm",  ".pbm",   ".pnm",  ".pxm",  ".pfm", ".sr",  ".ras",
                     ".jp2",  ".exr",  ".hdr", ".pic",  ".heic",  ".heif", ".avif", ".gif", ".jxl"});
}
bool is_video(const fs::path& p) {
  return has_ext(p, {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".mts", ".m2ts",
                     ".3gp", ".wmv", ".flv", ".ogv"});
}

// Whether a regular file of neither an image's nor a video's extension holds a
// video container (video_format of its first bytes): a camcorder's .ts, a
// clip saved as .bin. Pipes are not read ahead: their bytes would be lost.
bool holds_video(const fs::path& p) {
  std::error_code ec;
  if (is_image(p) || !fs::is_regular_file(p, ec)) return false;
  std::ifstream in(p, std::ios::binary);
  std::vector<uint8_t> head(400);
  in.read(reinterpret_cast<char*>(head.data()), std::streamsize(head.size()));
  head.resize(size_t(in.gcount()));
  return video_format(head) != nullptr;
}

// One input: an image file, or a video whose frames are read in order to the
// decoder's end. Containers' declared frame counts are often off (a truncated
// recording, an edited stream), so a video's `frames` is only the progress
// bar's estimate, unless per-frame intrinsics need it exact and it was
// counted by decoding.
struct Input {
  std::string path;
  bool video = false;
  long frames = 1;
  std::string stem = {};         // of --out's files (name_outputs)
  bool listed = false;           // found in a directory named on the command line
  const char* stream = nullptr;  // "a FIFO", ... (stream_file_kind): its frames are read once
};

// The frame count a video's header declares, for the progress bar: 0 where it
// is unknown, or the video does not open (it is then one failed input, as an
// image that does not open is).
long declared_frames(const std::string& video) {
  try {
    return std::max(0L, VideoFile(video).frame_count());
  } catch (const InputError&) {
    return 0;
  }
}

// The frames of a video that decode, counted by decoding them: those that
// per-frame intrinsics are matched to. A video that does not open has none.
long decoded_frames(const std::string& video) {
  try {
    return VideoFile(video).count_frames();
  } catch (const InputError&) {
    return 0;
  }
}

// The inputs named on the command line, a directory's images and videos in
// name order.
std::vector<Input> expand(const std::vector<std::string>& inputs) {
  std::vector<Input> out;
  const auto add = [&](const std::string& file, bool video, bool listed = false) {
    Input in{file, video};
    in.listed = listed;
    if (video) {
      // A FIFO (a camera's pipe) or a device gives its bytes once: its header is not read
      // ahead for the frame count, which would leave the frames to nobody.
      std::error_code ec;
      in.stream = stream_file_kind(fs::status(file, ec));
      in.frames = in.stream ? 0 : declared_frames(file);
    }
    out.push_back(in);
  };
  const auto holds_a_video = [](const fs::path& p) { return is_video(p) || holds_video(p); };
  for (const std::string& in : inputs) {
    std::error_code ec;
    if (in == "-") {  // standard input, as for most tools that read files
      const std::string stdin_file = stdin_path(in, "-", "image");
      add(stdin_file, holds_a_video(stdin_file));
      continue;
    }
    if (!fs::is_directory(in, ec)) {
      add(in, holds_a_video(in));
      continue;
    }
    std::vector<std::pair<std::string, bool>> files;  // each with whether it is a video
    std::vector<std::string> hidden;
    std::vector<std::pair<std::string, std::string>> unreadable;  // named as an image or video, no file
    std::vector<std::string> folders, others;                     // subdirectories; files of neither kind
    fs::directory_iterator it(in, ec);
    for (; !ec && it != fs::directory_iterator(); it.increment(ec)) {
      std::error_code type;
      const fs::path& p = it->path();
      if (!it->is_regular_file(type)) {
        // A broken link, a FIFO (which would wait for a writer), a socket, a device or a folder
        // that bears an image's or a video's name: left out, and said, not passed over.
        const std::string name = p.filename().string();
        const fs::file_status st = it->status(type);
        if (name[0] != '.' && (is_image(p) || is_video(p))) {
          const char* stream = stream_file_kind(st);
          unreadable.emplace_back(name, it->is_symlink(type) && !fs::exists(st) ? "a broken link"
                                        : stream                                ? stream
                                        : fs::is_directory(st)                  ? "a directory"
                                                                                : "not a file");
        } else if (name[0] != '.' && fs::is_directory(st)) {
          folders.push_back(name);
        }
        continue;
      }
      // Hidden files, as a shell's * leaves them out: a folder from a Mac holds
      // ._NAME.jpg beside each NAME.jpg, its AppleDouble metadata, no image.
      const bool image = is_image(p), video = !image && holds_a_video(p);
      if (!image && !video) {
        if (p.filename().string()[0] != '.') others.push_back(p.filename().string());
        continue;
      }
      if (p.filename().string()[0] == '.')
        hidden.push_back(p.string());
      else
        files.emplace_back(p.string(), video);
    }
    if (ec) throw InputError(in + ": cannot read the directory: " + ec.message());
    std::sort(files.begin(), files.end());
    std::sort(hidden.begin(), hidden.end());
    std::sort(unreadable.begin(), unreadable.end());
    std::sort(folders.begin(), folders.end());
    std::sort(others.begin(), others.end());
    std::string skipped =
        hidden.empty() ? ""
                       : std::to_string(hidden.size()) + " hidden file" + (hidden.size() > 1 ? "s" : "") +
                             " (a name starting with '.', such as " +
                             fs::path(hidden[0]).filename().string() + ") left out: name one to read it";
    if (!unreadable.empty())
      skipped += (skipped.empty() ? "" : "; ") + std::to_string(unreadable.size()) + " entr" +
                 (unreadable.size() > 1 ? "ies" : "y") +
                 " with an image's or video's name left out: not files (" + unreadable[0].first + ": " +
                 unreadable[0].second + (unreadable.size() > 1 ? ", ..." : "") + ")";
    if (!folders.empty())
      skipped += (skipped.empty() ? "" : "; ") + std::to_string(folders.size()) + " subdirector" +
                 (folders.size() > 1 ? "ies" : "y") + " (such as " + folders[0] +
                 ") not read: a directory's own files only; name one to read it";
    if (!others.empty())
      skipped += (skipped.empty() ? "" : "; ") + std::to_string(others.size()) + " other file" +
                 (others.size() > 1 ? "s" : "") + " (such as " + others[0] +
                 ") left out: neither an image's name nor a video";
    if (files.empty())
      throw InputError(in + ": directory holds no images or videos" +
                       (skipped.empty() ? "" : "; " + skipped));
    if (!skipped.empty())
      std::fprintf(stderr, "note: %s: %s\n", terminal_text(in).c_str(), terminal_text(skipped).c_str());
    for (const auto& [f, video] : files) add(f, video, true);
  }
  return out;
}

std::string frame_suffix(long frame) {
  char b[24];
  std::snprintf(b, sizeof b, "_%06ld", frame);
  return b;
}

// The stem of the video whose frames' files `stem` would be named as (VIDEO_ and six or more
// digits, frame_suffix), among `videos`; empty if none.
std::string video_of_frame_name(const std::string& stem, const std::set<std::string>& videos) {
  const size_t u = stem.rfind('_');
  if (u == std::string::npos || stem.size() - u - 1 < 6 ||
      !std::all_of(stem.begin() + long(u) + 1, stem.end(), [](char c) { return c >= '0' && c <= '9'; }))
    return "";
  return videos.count(stem.substr(0, u)) ? stem.substr(0, u) : "";
}

// Each input's stem for --out's files. Where inputs share one (a/x.jpg and
// b/x.jpg, x.jpg and x.png), the later ones take -2, -3, ... so that no
// result overwrites another; so does an image named as a video's frame
// (clip_000000.png beside clip.mp4), wherever it comes. With `say`, stderr
// tells which.
void name_outputs(std::vector<Input>& inputs, bool say) {
  std::set<std::string> taken, videos;
  for (const Input& in : inputs)
    if (in.video) videos.insert(fs::path(in.path).stem().string());
  for (Input& in : inputs) {
    const std::string stem = fs::path(in.path).stem().string();
    const std::string video = in.video ? "" : video_of_frame_name(stem, videos);
    in.stem = stem;
    for (int k = 2; (!video.empty() && in.stem == stem) || taken.count(in.stem); ++k)
      in.stem = stem + "-" + std::to_string(k);
    taken.insert(in.stem);
    if (in.video) videos.insert(in.stem);
    if (say && in.stem != stem)
      std::fprintf(stderr, "note: %s: written as %s_* (%s %s)\n", terminal_text(in.path).c_str(),
                   terminal_text(in.stem).c_str(),
                   video.empty() ? "another input has the name" : "a frame of the video named",
                   terminal_text(video.empty() ? stem : video + ".* is written as " + stem).c_str());
  }
}

// Why a hand has no metric pose (SPEC §6), in a user's words.
const char* degeneracy_said(Degeneracy reason) {
  switch (reason) {
    case Degeneracy::flat_2d:
      return "its 2D joints all sit on the root: no depth to solve for";
    case Degeneracy::behind_camera:
      return "the solve puts it behind the camera, t_z <= 0";
    case Degeneracy::non_positive_scale:
      return "its predicted scale is not positive";
    case Degeneracy::non_finite_input:
      return "the model gave a joint or scale that is not finite";
    case Degeneracy::bad_weights:
      return "a joint weight is negative or not finite";
    case Degeneracy::non_finite_result:
      return "the solve overflowed";
    case Degeneracy::none:
      break;
  }
  return "no metric solve";
}

void print_table(const std::string& name, const RgbImage& img, const std::vector<HandResult>& hands) {
  std::printf("%s (%dx%d): %zu hand%s\n", terminal_text(name).c_str(), img.width, img.height, hands.size(),
              hands.size() == 1 ? "" : "s");
  for (size_t k = 0; k < hands.size(); ++k) {
    const HandResult& h = hands[k];
    std::printf("  hand %zu  score %.3f  box [%.1f %.1f %.1f %.1f]  scale %.1f mm", k, h.score, h.box[0], h.box[1],
                h.box[2], h.box[3], h.scale * 1e3);
    if (h.degenerate)
      std::printf("  metric pose: degenerate (%s)\n", degeneracy_said(h.degenerate_reason));
    else {
      std::printf("  root (%.1f, %.1f, %.1f) mm", h.root_cam[0] * 1e3, h.root_cam[1] * 1e3, h.root_cam[2] * 1e3);
      // A solve with t_z > 0 is not degenerate (SPEC §6), but a joint at z <= 0 cannot be in the image:
      // the model's 2D and 3D layouts disagree, and the depth is not to be trusted.
      const int behind = joints_behind_camera(h);
      if (behind > 0) std::printf("  implausible: %d of %d joints behind the camera", behind, kNumJoints);
      std::printf("\n");
    }
  }
}

// Ctrl-C or SIGTERM while images are read: the image in hand is finished, and the run stops
// with what it has printed well-formed (a video's {"images": [...]} closed), instead of a JSON
// file cut mid-object. The handler is installed once the engine is built (a Ctrl-C while the
// model loads stops at once) and resets itself: a second signal stops at once as well.
volatile std::sig_atomic_t stop_signal = 0;

// While an input is read and decoded nothing is half-printed, and the read may wait as long
// as its writer likes (a FIFO, a pipe on standard input, a stalled network mount): a signal
// then ends the run at once, with the text it would end with, made beforehand (ReadingInput),
// rather than after an image that may never come. SIGTERM (`timeout`, systemd) is sent once.
volatile std::sig_atomic_t reading_input = 0;
struct StopText {
  char out[16] = "";            // what closes the JSON printed so far
  char err[2][320] = {"", ""};  // the stop's line, for SIGINT and SIGTERM
};
StopText stop_text;

void on_stop_signal(int sig) {
  stop_signal = sig;
  if (!reading_input) return;
  const char* err = stop_text.err[sig == SIGINT ? 0 : 1];
  if (::write(STDOUT_FILENO, stop_text.out, std::strlen(stop_text.out)) < 0 ||
      ::write(STDERR_FILENO, err, std::strlen(err)) < 0) {
  }
  ::_exit(128 + sig);
}

// The line a stopped run ends with; `expected` is Progress::kUnknown while a video
// is uncounted.
std::string stop_line(int sig, long units, long expected, bool json_closed) {
  return std::string("scalehp infer: ") + (sig == SIGINT ? "Ctrl-C" : "SIGTERM") + ": stopped after " +
         std::to_string(units) + (expected == Progress::kUnknown ? "" : " of " + std::to_string(expected)) +
         " images and frames" + (json_closed ? "; the JSON printed holds them, closed" : "") + "\n";
}

// Marks the reading of one input: a signal during it ends the run with the text that the
// run would stop with now, stdout flushed first so that nothing is held back.
class ReadingInput {
 public:
  ReadingInput(const char* close_json, long units, long expected, bool bar_on_tty) {
    flush_stdout();
    std::snprintf(stop_text.out, sizeof stop_text.out, "%s", close_json);
    for (int i = 0; i < 2; ++i)
      std::snprintf(stop_text.err[i], sizeof stop_text.err[i], "%s%s", bar_on_tty ? "\n" : "",
                    stop_line(i == 0 ? SIGINT : SIGTERM, units, expected, *close_json).c_str());
    std::atomic_signal_fence(std::memory_order_seq_cst);  // the text is whole before the handler may read it
    reading_input = 1;
  }
  ~ReadingInput() { reading_input = 0; }
  ReadingInput(const ReadingInput&) = delete;
  ReadingInput& operator=(const ReadingInput&) = delete;
};

class StopOnSignal {
 public:
  StopOnSignal() {
    stop_signal = 0;
    struct sigaction sa {};
    sa.sa_handler = on_stop_signal;
    sa.sa_flags = SA_RESETHAND | SA_RESTART;
    sigemptyset(&sa.sa_mask);
    for (int i = 0; i < 2; ++i) {
      ::sigaction(kSignals[i], &sa, &previous_[i]);
      // A signal ignored by whoever started the run (a shell's background job, nohup) stays so.
      if (previous_[i].sa_handler == SIG_IGN) ::sigaction(kSignals[i], &previous_[i], nullptr);
    }
  }
  ~StopOnSignal() {
    for (int i = 0; i < 2; ++i) ::sigaction(kSignals[i], &previous_[i], nullptr);
  }
  StopOnSignal(const StopOnSignal&) = delete;
  StopOnSignal& operator=(const StopOnSignal&) = delete;

 private:
  static constexpr int kSignals[2] = {SIGINT, SIGTERM};
  struct sigaction previous_[2];
};

int run_infer(const std::vector<std::string>& args) {
  if (wants_help(args)) {
    std::fputs(kHelp, stdout);
    return 0;
  }
  const ParsedArgs a =
      parse_args(args, {"--model", "--K", "--K-json", "--K-size", "--out", "--backend", "--device"},
                 {"--json"}, "infer");
  if (a.positional.empty()) throw InputError("needs at least one IMAGE, DIR or VIDEO (see scalehp infer --help)");
  if (a.has("--K") == a.has("--K-json")) throw InputError("needs exactly one of --K fx,fy,cx,cy and --K-json FILE");
  const bool sized = a.has("--K-size");
  const std::pair<int, int> K_size = sized ? parse_K_size(a.get("--K-size")) : std::pair<int, int>{0, 0};
  check_one_stdin(std::find(a.positional.begin(), a.positional.end(), "-") != a.positional.end(), "IMAGE -",
                  a.get("--model") == "-", "--model -");
  std::vector<Input> inputs = expand(a.positional);
  std::vector<Intrinsics<double>> Ks =
      a.has("--K") ? std::vector<Intrinsics<double>>{parse_K(a.get("--K"))} : read_K_json(a.get("--K-json"));
  if (Ks.size() != 1)  // one K per image and frame: the frames are counted, not taken from the header
    for (Input& in : inputs)
      if (in.video) {
        if (in.stream)
          throw InputError(in.path + ": is " + in.stream +
                           ", whose frames are read once: they cannot be counted beforehand for a K "
                           "apiece; give one K for them all");
        std::fprintf(stderr, "note: %s: counting its frames for the per-frame intrinsics\n",
                     terminal_text(in.path).c_str());
        in.frames = decoded_frames(in.path);
      }
  long expected = 0;   // images and frames, of the inputs whose count is known
  long uncounted = 0;  // videos whose count is not known until they are read: no header count, a stream
  for (const Input& in : inputs) {
    expected += in.frames;
    uncounted += in.video && in.frames == 0;
  }
  // The total the progress and a stop line give: not known while a video is uncounted.
  const auto total = [&] { return uncounted > 0 ? Progress::kUnknown : expected; };
  if (Ks.size() != 1 && long(Ks.size()) != expected)
    throw InputError(a.get("--K-json") + ": holds " + std::to_string(Ks.size()) + " intrinsics for " +
                     std::to_string(expected) + " images (give one, or one per image)");
  const std::string out = a.get("--out");
  name_outputs(inputs, !out.empty());
  if (!out.empty()) {
    std::error_code ec;
    // A link to nothing said "File exists": the link is there, and the directory is not.
    if (fs::is_symlink(out, ec) && !fs::exists(out, ec))
      throw InputError("--out " + out + ": cannot create the directory: a broken symbolic link (to " +
                       fs::read_symlink(out, ec).string() + ")");
    ec.clear();
    fs::create_directories(out, ec);
    if (!ec && !fs::is_directory(out, ec) && !ec) ec = std::make_error_code(std::errc::not_a_directory);
    if (ec) throw InputError("--out " + out + ": cannot create the directory: " + ec.message());
    // Said now, not at the first image's files after the model has loaded.
    if (::access(out.c_str(), W_OK | X_OK) != 0) {
      const int err = errno;
      throw InputError("--out " + out + ": cannot write into the directory" + system_reason(err));
    }
  }
  EngineOptions eo;
  eo.backend = a.get("--backend", "auto");
  eo.device = a.get("--device");
  auto engine = make_engine(open_model(a.get("--model")), eo);

  const bool json = a.on("--json");
  // One image named as a file: its result alone, not {"images": [...]}, which a directory's
  // images give however many it holds.
  const bool single = inputs.size() == 1 && !inputs[0].video && !inputs[0].listed;
  std::optional<nlohmann::json> result;                        // when single
  ImagesJson images;                                           // when not
  long units = 0;                              // images and frames read, and inputs that gave none
  std::set<std::pair<int, int>> scaled_sizes;  // --K-size: the image sizes K was scaled to, said once each
  int failures = 0;
  std::unique_ptr<Progress> bar;
  if (inputs.size() > 1 || inputs[0].video) bar = std::make_unique<Progress>("infer", total(), "img");
  auto fail = [&](const InputError& e) {
    ++failures;
    std::fprintf(stderr, "error: %s\n", terminal_text(e.what()).c_str());
  };
  auto skip = [&](const InputError& e) {  // an input that gave no image: one failed unit
    ++units;
    fail(e);
    if (bar) bar->step();
  };
  // One image or frame: `name` in messages and JSON, `stem` for --out's files,
  // `i` its place among the images and frames counted (that of its K where
  // there is one per image; -1 for a frame beyond its video's count).
  bool k_refused = false;  // by the last process(): its image's K, the size's check of it
  auto process = [&](const std::string& name, const std::string& stem, const RgbImage& img, long i,
                     bool frame) {
    ++units;
    k_refused = true;
    try {
      if (Ks.size() != 1 && (i < 0 || i >= long(Ks.size())))
        throw InputError(name + ": " + a.get("--K-json") + " holds no intrinsics for it");
      // Checked here as well as in the engine, to name the image and where its K came from.
      const std::string k_from = a.has("--K")   ? std::string("--K")
                                 : Ks.size() == 1 ? a.get("--K-json")
                                                  : a.get("--K-json") + " [" + std::to_string(i) + "]";
      const Intrinsics<double>& given = Ks.size() == 1 ? Ks[0] : Ks[size_t(i)];
      const Intrinsics<double> K = sized ? K_for_size(given, K_size, img.width, img.height,
                                                      name + ": " + k_from + " with --K-size", frame)
                                         : given;
      if (sized && (img.width != K_size.first || img.height != K_size.second) &&
          scaled_sizes.insert({img.width, img.height}).second)
        std::fprintf(stderr, "note: K scaled from %dx%d to %dx%d (%s first)\n", K_size.first, K_size.second,
                     img.width, img.height, terminal_text(name).c_str());
      check_intrinsics(K, img.width, img.height, name + ": " + k_from);
      k_refused = false;
      std::vector<HandResult> hands;
      try {  // a model that overflows on this image: say which image
        hands = engine->run(img, K);
      } catch (const InputError& e) {
        throw InputError(name + ": " + e.what());
      }
      nlohmann::json r = {{"image", name}, {"width", img.width}, {"height", img.height}};
      r["hands"] = nlohmann::json::array();
      for (const HandResult& h : hands) r["hands"].push_back(to_json(h));
      if (!out.empty()) {
        // Each file whole or not at all (write_file_bytes): a stopped run or a full disk
        // leaves no truncated image behind.
        const std::string base = (fs::path(out) / stem).string();
        for (const auto& [suffix, picture] :
             {std::pair<const char*, cv::Mat>{"_overlay.png", draw_overlay(img, hands)},
              {"_metric.png", draw_metric_views(hands)}}) {
          const std::vector<uint8_t> png = encode_png(picture);
          write_file_bytes(base + suffix, png.data(), png.size());
        }
        const std::string text = json_io::text(r, 1) + "\n";
        write_file_bytes(base + ".json", text.data(), text.size());
      }
      if (json && single)
        result = std::move(r);
      else if (json)
        images.add(r);
      else {
        if (bar) std::fflush(stderr);
        print_table(name, img, hands);
        flush_stdout();
      }
    } catch (const InputError& e) {
      fail(e);
    }
    if (bar) bar->step();
  };
  long first = 0;  // the place of the input's first image or frame among those counted
  const bool bar_on_tty = bar && isatty(STDERR_FILENO);
  // A ReadingInput for the next read: what a signal during it prints and how it ends.
  auto reading = [&] {
    return ReadingInput(json && !single && images.started() ? ImagesJson::kClose : "", units, total(),
                        bar_on_tty);
  };
  const StopOnSignal stop_on_signal;
  bool stopped = false;  // by a signal, with images or frames left unread
  CloseOnError close_on_error(images, json && !single);
  for (const Input& in : inputs) {
    if ((stopped = stop_signal != 0)) break;
    const std::string& stem = in.stem;
    const long here = first;
    first += in.frames;
    if (!in.video) {
      RgbImage img;
      DecodeNotes notes;
      try {
        const ReadingInput now = reading();
        img = load_image(in.path, &notes);
      } catch (const InputError& e) {
        skip(e);
        continue;
      }
      for (const std::string& n : notes.conversions)
        std::fprintf(stderr, "note: %s: %s\n", terminal_text(in.path).c_str(), n.c_str());
      process(in.path, stem, img, here, false);
      continue;
    }
    long frames = 0;
    bool left = false;               // the frames after one whose K was refused, left unread
    std::optional<InputError> none;  // why the video gave no frame: it counts as one input
    try {
      VideoFile video = [&] {
        const ReadingInput now = reading();
        return VideoFile(in.path);
      }();
      RgbImage img;
      auto next = [&] {
        const ReadingInput now = reading();
        return video.next(&img);
      };
      while (!(stopped = stop_signal != 0)) {  // process() reports its own errors
        try {
          if (!next()) break;
        } catch (const InputError& e) {  // a Motion JPEG frame that does not decode: the next may
          skip(e);
          ++frames;
          continue;
        }
        process(in.path + "#" + std::to_string(frames), stem + frame_suffix(frames), img,
                frames < in.frames ? here + frames : -1, true);
        ++frames;
        // One K for every frame: the next frames of this size would each be refused
        // alike, a line apiece (9000 for five minutes at 30 fps).
        if ((left = k_refused && Ks.size() == 1)) {
          std::fprintf(stderr,
                       "note: %s: its other frames left unread: of the same size, with the same K, they "
                       "would be refused alike\n",
                       terminal_text(in.path).c_str());
          break;
        }
      }
      if (frames == 0) throw InputError(in.path + ": no frame of the video decodes");
    } catch (const InputError& e) {
      none = e;
    }
    if (stopped) break;  // the video's frames are not all read: nothing to say of their count
    if (const long steps = std::max(frames, 1L); steps != in.frames) {
      expected += steps - in.frames;
      uncounted -= in.frames == 0;
      if (bar) bar->set_total(total());
    }
    if (none) skip(*none);
    // A stream's header was not read; a header that gives no count (0) declares nothing.
    if (frames != in.frames && frames > 0 && !left && !in.stream && (in.frames > 0 || Ks.size() != 1)) {
      if (Ks.size() != 1)  // the per-frame intrinsics were given for the frames counted before
        fail(InputError(in.path + ": " + std::to_string(frames) + " frames read, " +
                        std::to_string(in.frames) + " counted before"));
      else
        std::fprintf(stderr, "note: %s: %ld frame%s read; the file declares %ld\n",
                     terminal_text(in.path).c_str(), frames, frames == 1 ? "" : "s", in.frames);
    }
  }
  close_on_error.dismiss();
  if (bar) bar->finish();
  if (stopped) {
    const int sig = stop_signal;
    const bool close = json && !single && images.started();
    if (close) {
      images.finish();
      flush_stdout();  // out before the line says so: a second signal stops at once
    }
    std::fputs(stop_line(sig, units, total(), close).c_str(), stderr);
    return 128 + sig;
  }
  if (json && single && result)
    std::printf("%s\n", json_io::text(*result, 1).c_str());
  else if (json && !single)  // a directory or a video that gave nothing: {"images": []}, as --help says
    images.finish();
  if (failures && units == 1) return 2;
  if (failures) std::fprintf(stderr, "%d of %zu inputs failed\n", failures, size_t(units));
  return failures ? 2 : 0;
}

}  // namespace
}  // namespace scalehp::cli

SCALEHP_COMMAND(infer, "infer IMAGE... (--K fx,fy,cx,cy | --K-json FILE) [--model FILE] [--out DIR] [--json]",
                "detect hands and recover their metric 3D joints", scalehp::cli::run_infer);
