// `scalehp eval`: the FreiHAND evaluation protocol (SPEC §7).
//
//   scalehp eval --gt-xyz GT.json --pred-xyz PRED.json [--gt-K K.json]
//                [--gt-boxes B.json --pred-boxes P.json] [--json]
//
// compares prediction files with ground-truth files. Every mode of this command
// (this one, or one that runs a model over a dataset) only feeds samples to a
// MetricAccumulator (engine/metrics.h) and prints its summary with report().
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

#include "command.h"
#include "error.h"
#include "eval_model.h"
#include "hand_json.h"
#include "metrics.h"
#include "model_cli.h"
#include "number_text.h"

namespace scalehp::cli {
namespace {

const char kEvalHelp[] =
    "usage: scalehp eval --gt-xyz GT.json --pred-xyz PRED.json [--gt-K K.json]\n"
    "                    [--gt-boxes B.json --pred-boxes P.json] [--json]\n"
    "       scalehp eval [--model FILE] --data DIR [--limit N] [--box-threshold T]\n"
    "                    [--oracle-boxes] [--gt-parts 2d,3d,scale]\n"
    "                    [--backend vulkan|cpu|auto] [--device D] [--json]\n\n"
    "The second form runs the model over a dataset in the FreiHAND / synthetic layout (DIR/K.json,\n"
    "DIR/hands.json or DIR/xyz.json, DIR/rgb/%08d.jpg; a FreiHAND download's split folder,\n"
    "FreiHAND_pub_v2/evaluation, takes ../evaluation_K.json and ../evaluation_xyz.json), matches\n"
    "each ground-truth hand to the unused prediction of highest IoU (found at IoU >= 0.5) and adds\n"
    "det_recall (also split by COCO's box areas: det_recall_small below 32^2 px, _medium, _large\n"
    "from 96^2), j2d_px, and degenerate_hands and implausible_hands (found hands whose solve is\n"
    "degenerate or puts a joint behind the camera), with the keys of the Python reference's\n"
    "`ref.py eval`, and beside them gt_hands, found_hands, images, scale_count, the R and PA\n"
    "AUCs and the PCK curves, which it does not print. Two diagnoses, as in the reference:\n"
    "--oracle-boxes decodes every ground-truth hand from the query whose box overlaps its box\n"
    "most (isolates the hand decoder; det_recall is then 1 by construction); --gt-parts replaces\n"
    "the named parts of every matched hand (2D joints, unit-scale 3D joints, scale) by the\n"
    "ground truth's before the solve, to show which stream limits CS-MPJPE. Without --model it\n"
    "evaluates $SCALEHP_MODEL, else the bundled model.\n\n"
    "FreiHAND-protocol metrics (CS-, R-, PA-MPJPE, root errors, AUC over 0-50 mm, scale L1 of\n"
    "the IMR bone length; with --gt-K the 2D error in pixels; with boxes the detection recall\n"
    "at IoU 0.5). GT.json and PRED.json are lists of 21x3 joints in metres, one per sample;\n"
    "PRED.json may also be FreiHAND's [xyz_list, verts_list] submission. K.json is a list of\n"
    "3x3 intrinsics, box files a list per sample of [x0, y0, x1, y1] boxes.\n"
    "Prints a table, or with --json one JSON object. A metric with nothing to measure (no\n"
    "found hand, no ground-truth hand, a size class without hands) is n/a in the table and\n"
    "null in the JSON, never 0.\n";

// An option of eval's other form, named as such: `eval --data D --gt-xyz G` and `eval --gt-xyz G
// --pred-xyz P --limit 3` said "unknown argument", of options eval's help lists.
[[noreturn]] void unknown_option(const std::string& a, bool model_form) {
  const std::vector<std::string> model_options = {"--model",        "--data",    "--backend",
                                                  "--device",       "--limit",   "--box-threshold",
                                                  "--oracle-boxes", "--gt-parts"};
  const std::vector<std::string> file_options = {"--gt-xyz", "--pred-xyz", "--gt-K", "--gt-boxes",
                                                 "--pred-boxes"};
  const std::string model_form_name = "eval --data DIR", file_form_name = "eval --gt-xyz GT --pred-xyz PRED";
  const std::vector<std::string>& other = model_form ? file_options : model_options;
  if (std::find(other.begin(), other.end(), a) != other.end())
    throw InputError(a + " is an option of " + (model_form ? file_form_name : model_form_name) + ", not of " +
                     (model_form ? model_form_name : file_form_name) + " (see scalehp eval --help)");
  throw InputError("unknown argument '" + a + "' (see scalehp eval --help)");
}

struct EvalOptions {
  std::string gt_xyz, pred_xyz, gt_K, gt_boxes, pred_boxes;
  bool json = false;
};

EvalOptions parse_options(const std::vector<std::string>& args) {
  EvalOptions o;
  for (std::size_t i = 0; i < args.size(); ++i) {
    const std::string& a = args[i];
    auto value = [&](std::string& into) { into = option_value(args, &i); };
    if (a == "--json") o.json = true;
    else if (a == "--gt-xyz") value(o.gt_xyz);
    else if (a == "--pred-xyz") value(o.pred_xyz);
    else if (a == "--gt-K") value(o.gt_K);
    else if (a == "--gt-boxes") value(o.gt_boxes);
    else if (a == "--pred-boxes") value(o.pred_boxes);
    else
      unknown_option(a, /*model_form=*/false);
  }
  if (o.gt_xyz.empty() || o.pred_xyz.empty())
    throw InputError(
        "needs --data DIR, or --gt-xyz GT.json and --pred-xyz PRED.json (see scalehp eval --help)");
  if (o.gt_boxes.empty() != o.pred_boxes.empty()) throw InputError("--gt-boxes and --pred-boxes go together");
  return o;
}

void require_count(std::size_t got, std::size_t want, const std::string& file, const std::string& gt_file) {
  if (got != want)
    throw InputError(file + ": has " + std::to_string(got) + " samples but " + gt_file + " has " +
                     std::to_string(want));
}

// A file of poses whose median hand is larger than any hand is in another unit (most often
// millimetres): every metric of it would be off by that factor, without a word. The median, so
// that a few wild predictions do not count.
void check_metres(const std::vector<Joints3d>& poses, const std::string& file) {
  std::vector<double> s;
  for (const Joints3d& p : poses)
    if (const double v = imr_scale(p); std::isfinite(v)) s.push_back(v);
  if (s.empty()) return;
  std::sort(s.begin(), s.end());
  const size_t n = s.size();
  const double median = n % 2 ? s[n / 2] : (s[n / 2 - 1] + s[n / 2]) / 2;
  if (median <= kMaxHandScale) return;
  char m[32];
  std::snprintf(m, sizeof m, "%.3g", median);
  throw InputError(file + ": its median hand's IMR bones average " + m +
                   " m, where a person's average about 0.03 m: joints are metres (millimetres?)");
}

// Prediction files against ground-truth files.
void eval_prediction_files(const EvalOptions& o, MetricAccumulator& acc) {
  const std::vector<Joints3d> gt = json_io::load_xyz_list(o.gt_xyz, /*allow_submission=*/false);
  const std::vector<Joints3d> pred = json_io::load_xyz_list(o.pred_xyz, /*allow_submission=*/true);
  // No sample gave every metric as null with exit 0, where --data refuses an empty dataset.
  if (gt.empty()) throw InputError(o.gt_xyz + ": lists no sample to evaluate");
  require_count(pred.size(), gt.size(), o.pred_xyz, o.gt_xyz);
  check_metres(gt, o.gt_xyz);
  check_metres(pred, o.pred_xyz);
  // A ground-truth hand whose joints all but coincide: the Procrustes alignment divides by its
  // size (--data refuses it alike, eval_model.cpp's check_gt_joints).
  for (std::size_t i = 0; i < gt.size(); ++i)
    if (const double s = imr_scale(gt[i]); !(s >= kMinHandScale))
      throw InputError(o.gt_xyz + ": [" + std::to_string(i) + "]: a hand whose IMR bones average " +
                       format_general(s, 3) + " m is no hand: its joints all but coincide");
  std::vector<Intrinsics<double>> Ks;
  if (!o.gt_K.empty()) {
    Ks = json_io::load_K_list(o.gt_K);
    require_count(Ks.size(), gt.size(), o.gt_K, o.gt_xyz);
  }
  for (std::size_t i = 0; i < gt.size(); ++i) {
    const std::string sample = "[" + std::to_string(i) + "]";
    try {  // an error that overflows: say which sample, and of which files
      acc.add_pose(gt[i], pred[i]);
    } catch (const InputError& e) {
      throw InputError(o.pred_xyz + ": " + sample + " against " + o.gt_xyz + ": " + e.what());
    }
    acc.add_scale(imr_scale(gt[i]), imr_scale(pred[i]));
    try {
      if (!Ks.empty()) acc.add_projection(Ks[i], gt[i], pred[i]);
    } catch (const InputError& e) {
      throw InputError(o.pred_xyz + ": " + sample + " projected with " + o.gt_K + ": " + e.what());
    }
  }
  if (!o.gt_boxes.empty()) {
    const auto gt_boxes = json_io::load_box_lists(o.gt_boxes);
    const auto pred_boxes = json_io::load_box_lists(o.pred_boxes);
    require_count(pred_boxes.size(), gt_boxes.size(), o.pred_boxes, o.gt_boxes);
    for (std::size_t i = 0; i < gt_boxes.size(); ++i) acc.add_detections(gt_boxes[i], pred_boxes[i]);
  }
}

void report(const MetricSummary& s, bool json) {
  if (json)
    std::printf("%s\n", json_io::text(summary_json(s)).c_str());
  else std::fputs(summary_table(s).c_str(), stdout);
}

int run_model_eval(const std::vector<std::string>& args) {
  ModelEvalOptions o;
  bool json = false;
  for (std::size_t i = 0; i < args.size(); ++i) {
    const std::string& a = args[i];
    auto value = [&]() -> const std::string& { return option_value(args, &i); };
    if (a == "--json") json = true;
    else if (a == "--model") o.model = value();
    else if (a == "--data") o.data = value();
    else if (a == "--backend") o.backend = value();
    else if (a == "--device") o.device = value();
    else if (a == "--limit") o.limit = parse_count(a, value(), 1);
    else if (a == "--box-threshold") o.box_threshold = parse_score(a, value());
    else if (a == "--oracle-boxes") o.oracle_boxes = true;
    else if (a == "--gt-parts") parse_gt_parts(value(), o);
    else
      unknown_option(a, /*model_form=*/true);
  }
  if (o.data.empty()) throw InputError("needs --data DIR (and --model FILE, else the bundled model)");
  o.quiet = json;
  MetricAccumulator acc;
  const nlohmann::json j = eval_model(o, acc);
  if (json)
    std::printf("%s\n", json_io::text(j, 1).c_str());
  else {
    std::fputs(summary_table(acc.summary()).c_str(), stdout);
    auto fixed = [&](const char* key, int digits) {
      if (j[key].is_null()) return std::string("n/a");
      char buf[32];
      std::snprintf(buf, sizeof buf, "%.*f", digits, j[key].get<double>());
      return std::string(buf);
    };
    std::printf("det_recall %s (%d of %d hands; small %s, medium %s, large %s), j2d_px %s\n",
                fixed("det_recall", 4).c_str(), j["found_hands"].get<int>(), j["gt_hands"].get<int>(),
                fixed("det_recall_small", 4).c_str(), fixed("det_recall_medium", 4).c_str(),
                fixed("det_recall_large", 4).c_str(), fixed("j2d_px", 3).c_str());
    std::printf("of the found hands: %d degenerate, %d implausible (a joint behind the camera)\n",
                j["degenerate_hands"].get<int>(), j["implausible_hands"].get<int>());
  }
  return 0;
}

int run_eval(const std::vector<std::string>& args) {
  if (wants_help(args)) {
    std::fputs(kEvalHelp, stdout);
    return 0;
  }
  for (const std::string& a : args)
    if (a == "--model" || a == "--data") return run_model_eval(args);
  const EvalOptions o = parse_options(args);
  MetricAccumulator acc;
  eval_prediction_files(o, acc);
  report(acc.summary(), o.json);
  return 0;
}

}  // namespace
}  // namespace scalehp::cli

SCALEHP_COMMAND(eval, "eval --data DIR [--model FILE] | --gt-xyz GT --pred-xyz PRED ...",
                "a model's metrics on a dataset, or FreiHAND-protocol metrics of prediction files",
                scalehp::cli::run_eval);
