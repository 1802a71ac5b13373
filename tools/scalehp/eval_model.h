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
};

// Feeds every matched hand to `acc` and returns its summary plus det_recall,
// j2d_px and the counts.
nlohmann::json eval_model(const ModelEvalOptions& o, MetricAccumulator& acc);

}  // namespace scalehp::cli
