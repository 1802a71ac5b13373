// `scalehp`: the command-line front of the engine. Subcommands live in
// cmd_*.cpp and register themselves (command.h).
#include <algorithm>
#include <cstdio>
#include <cstring>
#include <exception>

#include "command.h"
#include "error.h"
#include "version.h"

namespace scalehp::cli {

static std::vector<Command>& registry() {
  static std::vector<Command> all;
  return all;
}

bool register_command(const Command& command) {
  registry().push_back(command);
  std::sort(registry().begin(), registry().end(),
            [](const Command& a, const Command& b) { return std::strcmp(a.name, b.name) < 0; });
  return true;
}

const std::vector<Command>& commands() { return registry(); }

static void print_usage(std::FILE* to) {
  std::fprintf(to, "scalehp %s: metric hand pose (ScaleHP) on Vulkan\n\nusage: scalehp COMMAND ...\n\n",
               version());
  for (const Command& c : commands()) std::fprintf(to, "  %s\n      %s\n", c.usage, c.summary);
  std::fprintf(to, "\n`scalehp COMMAND --help` tells more about one command.\n");
}

}  // namespace scalehp::cli

int main(int argc, char** argv) {
  using namespace scalehp::cli;
  if (argc < 2 || !std::strcmp(argv[1], "--help") || !std::strcmp(argv[1], "-h") ||
      !std::strcmp(argv[1], "help")) {
    print_usage(argc < 2 ? stderr : stdout);
    return argc < 2 ? 2 : 0;
  }
  if (!std::strcmp(argv[1], "--version")) {
    std::printf("scalehp %s\n", scalehp::version());
    return 0;
  }
  for (const Command& c : commands()) {
    if (std::strcmp(c.name, argv[1]) != 0) continue;
    std::vector<std::string> args(argv + 2, argv + argc);
    try {
      return c.run(args);
    } catch (const scalehp::InputError& e) {
      std::fprintf(stderr, "scalehp %s: %s\n", c.name, e.what());
      return 2;
    } catch (const std::exception& e) {
      std::fprintf(stderr, "scalehp %s: error: %s\n", c.name, e.what());
      return 1;
    }
  }
  std::fprintf(stderr, "scalehp: unknown command '%s'\n\n", argv[1]);
  print_usage(stderr);
  return 2;
}
