#pragma once
// `scalehp eval --model FILE --data DIR` (see eval_model.cpp).
#include <nlohmann/json.hpp>
#include <string>

#include "metrics.h"

namespace scalehp::cli {

struct ModelEvalOptions {
  std::string model, data, backend = "auto", device;
  long limit = -1;             // first N images only
  double box_threshold = -1;   // < 0: the model's
  bool quiet = false;
  // Diagnoses (the reference's --oracle-boxes and --gt-parts): every
  // ground-truth hand decoded from the query overlapping its box most; the
  // matched hands' 2D joints, unit-scale 3D joints and/or scale replaced by the
  // ground truth's before the solve.
  bool oracle_boxes = false;
  bool gt_2d = false, gt_3d = false, gt_scale = false;
};

// "2d,3d,scale" (any subset, comma-separated) into o's gt_* flags; an unknown
// part is an InputError naming it.
void parse_gt_parts(const std::string& parts, ModelEvalOptions& o);

// Feeds every matched hand to `acc` and returns its summary plus det_recall,
// j2d_px and the counts.
nlohmann::json eval_model(const ModelEvalOptions& o, MetricAccumulator& acc);

}  // namespace scalehp::cli
