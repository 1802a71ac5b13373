#pragma once
// JSON text parsed as nlohmann::json::parse does, with one more check: an object that gives
// a key twice. nlohmann, like Python's json, keeps the last of them without a word, so a
// model header listing a tensor twice, or a solve input with two "K", was read as one of
// its readings. Every file the engine reads goes through here.
#include <nlohmann/json.hpp>
#include <string>

namespace scalehp {

// The parse of [begin, end). Parse errors throw as nlohmann's do; a key given twice in one
// object throws InputError("'KEY' is given twice in one object"), for the caller to prefix
// with the file's name (the first such key in the text, in tools/python's words).
nlohmann::json parse_json(const char* begin, const char* end);
inline nlohmann::json parse_json(const std::string& text) {
  return parse_json(text.data(), text.data() + text.size());
}

}  // namespace scalehp
