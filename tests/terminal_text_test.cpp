// terminal_text (engine/error.h): what the command-line tools print of a name
// from the file system or of a file's own bytes. Its twin, tools/python's
// files.terminal_text, is checked against the same table.
#include <gtest/gtest.h>

#include <string>
#include <utility>

#include "error.h"

namespace {

TEST(TerminalText, KeepsUtf8AndEscapesControlsAndInvalidBytes) {
  const std::pair<std::string, std::string> cases[] = {
      {"plain/name.jpg", "plain/name.jpg"},
      {"M\xc3\xbcller \xe6\x97\xa5\xe6\x9c\xac \xf0\x9f\x96\x90.png",
       "M\xc3\xbcller \xe6\x97\xa5\xe6\x9c\xac \xf0\x9f\x96\x90.png"},
      {"a\nb\tc\rd", "a\\x0ab\\x09c\\x0dd"},  // C0: a newline would split the message
      {"\x1b[31mred\x1b]0;title\x07", "\\x1b[31mred\\x1b]0;title\\x07"},  // escape sequences
      {"del\x7f", "del\\x7f"},
      {"csi\xc2\x9b"
       "2J \xc2\x80 \xc2\xa0",
       "csi\\xc2\\x9b2J \\xc2\\x80 \xc2\xa0"},                        // C1 escaped, U+00A0 kept
      {"bad\xff\xfe", "bad\\xff\\xfe"},                               // not UTF-8
      {"cut\xc3", "cut\\xc3"},                                        // a sequence cut short
      {"\xe6\x97x", "\\xe6\\x97x"},                                   // ... and interrupted
      {"over\xc0\xaf\xe0\x80\xaf", "over\\xc0\\xaf\\xe0\\x80\\xaf"},  // overlong forms
      {"sur\xed\xa0\x80", "sur\\xed\\xa0\\x80"},                      // a UTF-16 surrogate
      {"big\xf4\x90\x80\x80", "big\\xf4\\x90\\x80\\x80"},             // past U+10FFFF
      {"max\xf4\x8f\xbf\xbf", "max\xf4\x8f\xbf\xbf"},                 // U+10FFFF itself
      {"back\\slash", "back\\slash"},
      {"", ""},
  };
  for (const auto& [in, want] : cases) EXPECT_EQ(scalehp::terminal_text(in), want) << in;
}

}  // namespace
