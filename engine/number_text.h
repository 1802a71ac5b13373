#pragma once
// Numbers as text in the "C" locale's terms, whatever locale the process has set. An
// application that embeds the engine may set one whose decimal point is a comma (Qt sets
// the user's at start), and under it printf's %g and std::to_string write 0.25 as "0,25":
// attributes would not read back, and messages, the metrics table and overlay labels would
// not read as tools/python's (Python's formatting ignores the locale). std::to_chars does not
// look at the locale.
#include <charconv>
#include <string>
#include <system_error>

namespace scalehp {

namespace number_text_detail {
inline std::string to_chars(double v, std::chars_format format, int precision) {
  // The longest fixed form of a double is 309 digits before the point.
  std::string text(330 + size_t(precision < 0 ? 0 : precision), '\0');
  const auto [end, err] = std::to_chars(text.data(), text.data() + text.size(), v, format, precision);
  if (err != std::errc()) return "?";
  text.resize(size_t(end - text.data()));
  return text;
}
}  // namespace number_text_detail

// printf's "%.{precision}g" in the "C" locale ("%g" with the default 6).
inline std::string format_general(double v, int precision = 6) {
  return number_text_detail::to_chars(v, std::chars_format::general, precision);
}

// printf's "%.{digits}f" in the "C" locale; std::to_string(v) is format_fixed(v, 6).
inline std::string format_fixed(double v, int digits) {
  return number_text_detail::to_chars(v, std::chars_format::fixed, digits);
}

// The shortest text that std::from_chars reads back to v, with a '.' always.
inline std::string format_shortest(double v) {
  char b[32];  // the longest double, "-2.2250738585072014e-308", takes 24
  return std::string(b, std::to_chars(b, b + sizeof b, v).ptr);
}

// `text` right-aligned in `width` characters, as printf's "%{width}s" aligns it.
inline std::string pad_left(const std::string& text, size_t width) {
  return text.size() >= width ? text : std::string(width - text.size(), ' ') + text;
}

// `text` left-aligned in `width` characters, as printf's "%-{width}s" aligns it.
inline std::string pad_right(const std::string& text, size_t width) {
  return text.size() >= width ? text : text + std::string(width - text.size(), ' ');
}

}  // namespace scalehp
