#include "json_parse.h"

#include <set>
#include <vector>

#include "error.h"

namespace scalehp {

nlohmann::json parse_json(const char* begin, const char* end) {
  // The keys seen so far in each object being read, innermost last.
  std::vector<std::set<std::string>> open;
  std::string twice;
  const nlohmann::json::parser_callback_t check = [&](int, nlohmann::json::parse_event_t event,
                                                      nlohmann::json& parsed) {
    using E = nlohmann::json::parse_event_t;
    if (event == E::object_start) {
      open.emplace_back();
    } else if (event == E::object_end) {
      open.pop_back();
    } else if (event == E::key && twice.empty() && !open.empty() &&
               !open.back().insert(parsed.get<std::string>()).second) {
      twice = parsed.get<std::string>();
    }
    return true;
  };
  nlohmann::json j = nlohmann::json::parse(begin, end, check);
  if (!twice.empty()) throw InputError("'" + terminal_text(twice) + "' is given twice in one object");
  return j;
}

}  // namespace scalehp
