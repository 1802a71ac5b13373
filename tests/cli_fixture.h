// Running build/scalehp from a test as a user runs it: a temporary directory
// per test, and the exit code, stdout and stderr of one command line.
#pragma once

#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

namespace scalehp::test {

struct CliRun {
  int rc;  // exit code, -1 when the process did not exit normally
  std::string out, err;
};

// The whole file, byte for byte; empty when it cannot be read.
inline std::string slurp(const std::filesystem::path& p) {
  std::ifstream f(p, std::ios::binary);
  std::stringstream s;
  s << f.rdbuf();
  return s.str();
}

class CliTest : public ::testing::Test {
 protected:
  void SetUp() override {
    const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
    dir_ = std::filesystem::path(::testing::TempDir()) /
           ("scalehp_" + std::string(info->test_suite_name()) + "_" + info->name() + "_" +
            std::to_string(::getpid()));
    std::filesystem::create_directories(dir_);
  }
  void TearDown() override { std::filesystem::remove_all(dir_); }

  std::string path(const std::string& name) const { return (dir_ / name).string(); }

  // build/scalehp (or `binary`) with `args`; `env` (VAR=value …) goes before the command.
  CliRun run(const std::string& args, const std::string& env = "",
             const std::string& binary = SCALEHP_CLI) const {
    const std::string out = path("stdout"), err = path("stderr");
    const std::string cmd = env + " '" + binary + "' " + args + " > " + out + " 2> " + err;
    const int status = std::system(cmd.c_str());
    return {WIFEXITED(status) ? WEXITSTATUS(status) : -1, slurp(out), slurp(err)};
  }

  // The `env` prefix that runs a command as a user without privileges, who cannot read what
  // permissions forbid (root reads everything): "" when the tests do not run as root, and
  // setpriv to nobody when they do; false when neither works, or nobody cannot run the
  // binary or read one of `needs` (a checkout in root's home).
  bool unprivileged(std::string* prefix, const std::vector<std::string>& needs) const {
    *prefix = "";
    if (::geteuid() != 0) return true;
    *prefix = "setpriv --reuid=65534 --regid=65534 --clear-groups";
    std::string check = *prefix + " '" + std::string(SCALEHP_CLI) + "' --version > /dev/null 2>&1";
    for (const std::string& p : needs) check += " && " + *prefix + " test -r '" + p + "'";
    return std::system(check.c_str()) == 0;
  }

  std::filesystem::path dir_;
};

}  // namespace scalehp::test
