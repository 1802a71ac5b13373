// `scalehp eval --model FILE --data DIR`: the model over a dataset in the
// FreiHAND / synthetic layout, with the Python reference's matching and keys
// (tools/python/ref.py eval): each ground-truth hand takes the unused
// prediction of highest IoU; at IoU >= 0.5 it is found and its pose errors
// count, otherwise it counts against det_recall only. det_recall_small,
// _medium and _large split it by COCO's box-area classes. --oracle-boxes and
// --gt-parts are the reference's diagnoses (see eval_model.h). degenerate_hands and
// implausible_hands count the found hands whose solve is degenerate (SPEC §6) or puts a joint
// behind the camera (joints_behind_camera).
#include "eval_model.h"

#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <numeric>

#include "error.h"
#include "hand_json.h"
#include "hand_result.h"
#include "image.h"
#include "model_cli.h"
#include "number_text.h"
#include "progress.h"
#include "solver.h"

namespace scalehp::cli {
namespace {

namespace fs = std::filesystem;

struct GtHand {
  Joints3d xyz;
  Joints2d uv;
  Box box;
  std::string where;  // "PATH: [i][k].box" for a box hands.json gives; empty for one derived from xyz
};

// The dataset's `what` file ("K" or "xyz"): in dir, what.json, training_what.json
// or evaluation_what.json; else, for a split folder of a FreiHAND download
// (FreiHAND_pub_v2/evaluation), the parent's evaluation_what.json. Empty if none
// (the reference's rule, tools/python/scalehp_ref/data.py).
std::string annotation_file(const std::string& dir, const std::string& what) {
  for (const std::string& n : {what + ".json", "training_" + what + ".json", "evaluation_" + what + ".json"})
    if (fs::exists(fs::path(dir) / n)) return (fs::path(dir) / n).string();
  // Absolute: `--data .` inside the split folder had no name to look for.
  const fs::path d = fs::absolute(dir).lexically_normal();
  const fs::path split = d.has_filename() ? d.filename() : d.parent_path().filename();
  const fs::path up = (d.has_filename() ? d : d.parent_path()).parent_path();
  const fs::path p = up / (split.string() + "_" + what + ".json");
  return !split.empty() && fs::exists(p) ? p.string() : "";
}

// A dataset directory that is not one, or cannot be listed: said so first, rather
// than as "no K.json" or a filesystem error from the lookups below.
void check_data_dir(const std::string& dir) {
  std::error_code ec;
  if (!fs::exists(dir, ec) && !ec) throw InputError(dir + ": no such directory");
  if (!ec && !fs::is_directory(dir, ec) && !ec)
    throw InputError(dir + ": not a directory (a dataset is a folder)");
  if (!ec) fs::directory_iterator(dir, ec);
  if (ec) throw InputError(dir + ": cannot read the directory: " + ec.message());
}

// A FreiHAND download's root holds its splits' annotations but their images in
// training/rgb and evaluation/rgb: say which folder to pass instead of failing on rgb/.
void refuse_freihand_root(const std::string& dir) {
  if (fs::is_directory(fs::path(dir) / "rgb")) return;
  std::vector<std::string> splits;
  for (const char* s : {"evaluation", "training"})
    if (fs::is_directory(fs::path(dir) / s / "rgb")) splits.push_back(s);
  if (splits.empty()) return;
  std::string where, pass;
  for (size_t i = 0; i < splits.size(); ++i) {
    where += (i ? " and " : "") + splits[i] + "/rgb";
    pass += (i ? " or " : "") + (fs::path(dir) / splits[i]).string();
  }
  throw InputError(dir + ": a FreiHAND download, whose images are in " + where + ": pass " + pass);
}

// Refuses (InputError naming `file` and `at`) a ground-truth hand that cannot be one in metres in
// the camera frame: a joint at z <= 0 (another frame, or flipped axes), IMR bones that average
// more than kMaxHandScale (another unit, most often millimetres), or less than kMinHandScale
// (joints that all but coincide). Metrics against it would mean nothing. The reference's
// data._check_xyz.
void check_gt_joints(const Joints3d& xyz, const std::string& file, const std::string& at) {
  for (int j = 0; j < kNumJoints; ++j)
    if (!(xyz(j, 2) > 0)) {
      char z[32];
      std::snprintf(z, sizeof z, "%g", xyz(j, 2));
      throw InputError(file + ": " + at + "[" + std::to_string(j) + "]: z = " + z +
                       " m puts a ground-truth joint behind the camera (joints are metres in the camera frame)");
    }
  const double s = imr_scale(xyz);
  if (s > kMaxHandScale)
    throw InputError(file + ": " + at + ": a hand whose IMR bones average " + format_general(s, 3) +
                     " m is no hand: joints are metres in the camera frame (millimetres?)");
  if (!(s >= kMinHandScale))
    throw InputError(file + ": " + at + ": a hand whose IMR bones average " + format_general(s, 3) +
                     " m is no hand: its joints all but coincide");
}

// Per image the visible ground-truth hands: hands.json (the project's
// datasets), or FreiHAND's xyz.json with the box of the projected joints
// grown by 15% of its longer side (as the reference does).
std::vector<std::vector<GtHand>> load_hands(const std::string& dir, const std::vector<Intrinsics<double>>& Ks) {
  std::vector<std::vector<GtHand>> out;
  const std::string hp = (fs::path(dir) / "hands.json").string();
  if (fs::exists(hp)) {
    const nlohmann::json doc = json_io::load_file(hp);
    if (!doc.is_array()) throw InputError(hp + ": expected a list (one entry per image)");
    for (size_t i = 0; i < doc.size(); ++i) {
      std::vector<GtHand> hands;
      if (!doc[i].is_array()) throw InputError(hp + ": [" + std::to_string(i) + "]: expected a list of hands");
      for (size_t k = 0; k < doc[i].size(); ++k) {
        const nlohmann::json& h = doc[i][k];
        const std::string at = "[" + std::to_string(i) + "][" + std::to_string(k) + "]";
        if (!h.is_object()) throw InputError(hp + ": " + at + ": expected an object");
        if (h.contains("visible") && h["visible"].is_boolean() && !h["visible"].get<bool>()) continue;
        for (const char* key : {"xyz", "uv", "box"})
          if (!h.contains(key)) throw InputError(hp + ": " + at + ": missing '" + key + "'");
        GtHand g;
        g.xyz = json_io::joints3(h["xyz"], hp, at + ".xyz");
        check_gt_joints(g.xyz, hp, at + ".xyz");
        g.uv = json_io::joints2(h["uv"], hp, at + ".uv");
        json_io::check_pixels(g.uv.data(), kNumJoints, 2, hp, at + ".uv");  // Joints2 is row-major
        const Eigen::VectorXd b = json_io::vector(h["box"], 4, hp, at + ".box");
        g.box = {b[0], b[1], b[2], b[3]};
        json_io::check_pixels(g.box.data(), 1, 4, hp, at + ".box");
        g.where = hp + ": " + at + ".box";
        // An inverted or empty box made its hand a miss without a word (IoU 0 with any box).
        if (!(g.box[2] > g.box[0] && g.box[3] > g.box[1]))
          throw InputError(g.where +
                           ": must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0 (a hand covers pixels)");
        hands.push_back(g);
      }
      out.push_back(hands);
    }
    return out;
  }
  const std::string xp = annotation_file(dir, "xyz");
  if (xp.empty()) throw InputError(dir + ": neither hands.json nor xyz.json");
  const std::vector<Joints3d> xyz = json_io::load_xyz_list(xp, false);
  for (size_t i = 0; i < xyz.size() && i < Ks.size(); ++i) {
    GtHand g;
    g.xyz = xyz[i];
    check_gt_joints(g.xyz, xp, "[" + std::to_string(i) + "]");
    g.uv = project(Ks[i], xyz[i]);
    const Eigen::Vector2d lo = g.uv.colwise().minCoeff(), hi = g.uv.colwise().maxCoeff();
    const double m = 0.15 * (hi - lo).maxCoeff();
    g.box = {lo[0] - m, lo[1] - m, hi[0] + m, hi[1] + m};
    out.push_back({g});
  }
  if (xyz.size() != Ks.size())
    throw InputError(xp + ": " + std::to_string(xyz.size()) + " poses but " + std::to_string(Ks.size()) + " intrinsics");
  return out;
}

// A dataset's image that is a FIFO, a socket or a device: reading it would wait for a writer
// that may never come (a FIFO), or read forever (/dev/zero). infer reads one a user names;
// a dataset's images are files. The reference's data._refuse_special_file.
void refuse_special_file(const std::string& path) {
  std::error_code ec;
  if (const char* kind = stream_file_kind(fs::status(path, ec)))
    throw InputError(path + ": " + kind + ", not an image file (a dataset's images are files)");
}

// Image i of a dataset, in its directory: rgb/%08d.jpg.
std::string image_name(size_t i) {
  char name[32];
  std::snprintf(name, sizeof name, "rgb/%08zu.jpg", i);
  return name;
}

// Each of the first n images can be opened, before the first is evaluated: one missing near
// the end of FreiHAND's 32560 was found after all those before it (an hour on the CPU
// backend), and their metrics were lost. The reference's HandDataset._check_images.
void check_images_open(const std::string& dir, size_t n) {
  for (size_t i = 0; i < n; ++i) {
    const std::string path = (fs::path(dir) / image_name(i)).string();
    refuse_special_file(path);  // first: opening a FIFO waits for a writer
    std::error_code ec;
    if (fs::is_directory(path, ec)) throw InputError(path + ": is a directory, not an image file");
    const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
    if (fd < 0) throw InputError(path + ": cannot open the image file" + system_reason(errno));
    ::close(fd);
  }
}

// IoU as the reference's iou_xyxy (no clamping of the areas).
double iou_xyxy(const Box& a, const Box& b) {
  const double x0 = std::max(a[0], b[0]), y0 = std::max(a[1], b[1]);
  const double x1 = std::min(a[2], b[2]), y1 = std::min(a[3], b[3]);
  const double inter = std::max(0.0, x1 - x0) * std::max(0.0, y1 - y0);
  const double u = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
  return u > 0 ? inter / u : 0.0;
}

// COCO's object sizes by the ground-truth box's area in image pixels (the
// reference's metrics.size_class): small below 32^2, large from 96^2.
constexpr const char* kSizeClasses[] = {"small", "medium", "large"};

int size_class(const Box& b) {
  const double area = std::max(0.0, b[2] - b[0]) * std::max(0.0, b[3] - b[1]);
  return area < 32.0 * 32.0 ? 0 : area < 96.0 * 96.0 ? 1 : 2;
}

// The hand re-solved (SPEC §6) with the ground truth's parts in place of the
// chosen predicted ones, as the reference's substitute_gt: 2D joints in
// pixels, the root-relative joints over the IMR scale, the IMR scale.
HandResult substitute_gt(const HandResult& h, const GtHand& g, const Intrinsics<double>& K,
                         const ModelEvalOptions& o) {
  const double s_gt = imr_scale(g.xyz);
  SolverInput<double> in;
  for (int j = 0; j < kNumJoints; ++j) {
    for (int a = 0; a < 2; ++a) in.joints_2d(j, a) = o.gt_2d ? g.uv(j, a) : h.joints_2d[size_t(j)][size_t(a)];
    for (int a = 0; a < 3; ++a)
      in.joints_rel(j, a) = o.gt_3d ? (g.xyz(j, a) - g.xyz(0, a)) / s_gt : h.joints_rel[size_t(j)][size_t(a)];
  }
  in.scale = o.gt_scale ? s_gt : h.scale;
  HandResult r = h;
  r.scale = in.scale;
  for (int j = 0; j < kNumJoints; ++j) {
    for (int a = 0; a < 2; ++a) r.joints_2d[size_t(j)][size_t(a)] = in.joints_2d(j, a);
    for (int a = 0; a < 3; ++a) r.joints_rel[size_t(j)][size_t(a)] = in.joints_rel(j, a);
  }
  set_solution(r, solve_hands(K, {in})[0]);
  return r;
}

}  // namespace

void parse_gt_parts(const std::string& parts, ModelEvalOptions& o) {
  size_t at = 0;
  while (at <= parts.size()) {
    const size_t end = std::min(parts.find(',', at), parts.size());
    const std::string p = parts.substr(at, end - at);
    if (p == "2d") o.gt_2d = true;
    else if (p == "3d") o.gt_3d = true;
    else if (p == "scale") o.gt_scale = true;
    else if (p.empty())  // "," was taken as no part, the diagnosis silently off
      throw InputError("--gt-parts: an empty part in '" + parts + "' (choose from 2d, 3d, scale)");
    else
      throw InputError("--gt-parts: unknown part '" + p + "' (choose from 2d, 3d, scale)");
    at = end + 1;
  }
}

nlohmann::json eval_model(const ModelEvalOptions& o, MetricAccumulator& acc) {
  check_data_dir(o.data);
  refuse_freihand_root(o.data);
  const std::string kp = annotation_file(o.data, "K");
  if (kp.empty()) {
    // generate.py writes K.json last, and keeps partial.jsonl until it has (docs/SYNTH.md)
    std::error_code ec;
    if (std::filesystem::is_regular_file(std::filesystem::path(o.data) / "partial.jsonl", ec))
      throw InputError(o.data +
                       ": no K.json: generate.py was stopped while it wrote this dataset (its "
                       "partial.jsonl is there); the same generate.py command finishes it");
    throw InputError(o.data + ": no K.json");
  }
  const std::vector<Intrinsics<double>> Ks = json_io::load_K_list(kp);
  const std::vector<std::vector<GtHand>> gt = load_hands(o.data, Ks);
  if (gt.size() != Ks.size())
    throw InputError(o.data + ": " + std::to_string(Ks.size()) + " intrinsics but " + std::to_string(gt.size()) +
                     " annotations");
  size_t n = Ks.size();
  if (o.limit >= 0) n = std::min(n, size_t(o.limit));
  if (n == 0) throw InputError(o.data + ": no images to evaluate (its K.json lists none)");
  EngineOptions eo;
  eo.backend = o.backend;
  eo.device = o.device;
  eo.box_threshold = o.box_threshold;
  check_images_open(o.data, n);
  auto engine = make_engine(open_model(o.model), eo, o.quiet);
  size_t gt_by_size[3] = {0, 0, 0}, found_by_size[3] = {0, 0, 0};  // per kSizeClasses
  double e2d_sum = 0;
  size_t n_degenerate = 0, n_implausible = 0;  // found hands (SPEC 6; a joint at z <= 0)
  Progress bar("eval", long(n), "img");
  for (size_t i = 0; i < n; ++i) {
    const std::string name = image_name(i);
    const std::string image_path = (fs::path(o.data) / name).string();
    refuse_special_file(image_path);
    const RgbImage img = load_image(image_path);
    check_intrinsics(Ks[i], img.width, img.height, kp + " [" + std::to_string(i) + "] (" + name + ")");
    // A given box wholly off its image is a hand no detector can find (and --oracle-boxes
    // decoded some query for it, counted as found).
    for (const GtHand& g : gt[i])
      if (!g.where.empty() && box_outside_image(g.box, img.width, img.height))
        throw InputError(g.where + ": lies wholly outside its " + std::to_string(img.width) + "x" +
                         std::to_string(img.height) + " image");
    std::vector<HandResult> hands;
    try {  // a model that overflows on this image: say which image
      if (!o.oracle_boxes) {
        hands = engine->run(img, Ks[i]);
      } else if (!gt[i].empty()) {
        std::vector<std::array<double, 4>> boxes;
        for (const GtHand& g : gt[i]) boxes.push_back({g.box[0], g.box[1], g.box[2], g.box[3]});
        hands = engine->run_with_boxes(img, Ks[i], boxes);
      }
    } catch (const InputError& e) {
      throw InputError((fs::path(o.data) / name).string() + ": " + e.what());
    }
    std::vector<bool> used(hands.size(), false);
    for (size_t gi = 0; gi < gt[i].size(); ++gi) {
      const GtHand& g = gt[i][gi];
      const int size = size_class(g.box);
      ++gt_by_size[size];
      double best = 0;
      int bi = -1;
      if (o.oracle_boxes) {
        bi = int(gi), best = 1.0;  // the hand decoded for this box
      } else {
        for (size_t j = 0; j < hands.size(); ++j) {
          if (used[j]) continue;
          const double v = iou_xyxy(g.box, {hands[j].box[0], hands[j].box[1], hands[j].box[2], hands[j].box[3]});
          if (v > best) best = v, bi = int(j);
        }
      }
      if (bi < 0 || best < 0.5) continue;
      used[size_t(bi)] = true;
      ++found_by_size[size];
      const HandResult h = (o.gt_2d || o.gt_3d || o.gt_scale) ? substitute_gt(hands[size_t(bi)], g, Ks[i], o)
                                                              : hands[size_t(bi)];
      Joints3d pred;
      Joints2d p2;
      for (int j = 0; j < kNumJoints; ++j) {
        for (int a = 0; a < 3; ++a) pred(j, a) = h.joints_cam[size_t(j)][size_t(a)];
        for (int a = 0; a < 2; ++a) p2(j, a) = h.joints_2d[size_t(j)][size_t(a)];
      }
      acc.add_pose(g.xyz, pred);
      acc.add_scale(imr_scale(g.xyz), h.scale);
      e2d_sum += (p2 - g.uv).rowwise().norm().mean();
      n_degenerate += h.degenerate ? 1 : 0;
      n_implausible += joints_behind_camera(h) > 0 ? 1 : 0;
    }
    bar.step();
  }
  bar.finish();
  const MetricSummary s = acc.summary();
  nlohmann::json j = summary_json(s);
  // The prediction files' 2D error and box recall, which this form measures itself (j2d_px,
  // det_recall): their counts would read 0 beside the figures.
  for (const char* unused : {"count_2d", "skipped_2d", "gt_boxes"}) j.erase(unused);
  // The reference's keys beside the metrics' own.
  const size_t n_gt = std::accumulate(std::begin(gt_by_size), std::end(gt_by_size), size_t(0));
  const size_t n_found = std::accumulate(std::begin(found_by_size), std::end(found_by_size), size_t(0));
  // No ground-truth hand (images of no hands): recall is undefined, as for a size class.
  j["det_recall"] = n_gt ? nlohmann::json(double(n_found) / double(n_gt)) : nlohmann::json(nullptr);
  for (int c = 0; c < 3; ++c)
    j[std::string("det_recall_") + kSizeClasses[c]] =
        gt_by_size[c] ? nlohmann::json(double(found_by_size[c]) / double(gt_by_size[c])) : nlohmann::json(nullptr);
  j["j2d_px"] = s.count ? nlohmann::json(e2d_sum / double(s.count)) : nlohmann::json(nullptr);
  j["gt_hands"] = n_gt;
  j["found_hands"] = n_found;
  j["degenerate_hands"] = n_degenerate;
  j["implausible_hands"] = n_implausible;
  j["images"] = n;
  return j;
}

}  // namespace scalehp::cli
