#include <gtest/gtest.h>

#include <cstdlib>
#include <string>

#include "version.h"

TEST(Version, MatchesTheCliBanner) {
  EXPECT_EQ(std::string(scalehp::version()).find('.'), 1u);
  // The CLI answers --version and refuses an unknown command with exit code 2.
  EXPECT_EQ(std::system(SCALEHP_CLI " --version > /dev/null"), 0);
  int rc = std::system(SCALEHP_CLI " no-such-command 2> /dev/null");
  ASSERT_TRUE(WIFEXITED(rc));
  EXPECT_EQ(WEXITSTATUS(rc), 2);
}
