#pragma once
// Subcommands of the `scalehp` tool. A cmd_*.cpp file defines
//
//   static int run_solve(const std::vector<std::string>& args) { ... }
//   SCALEHP_COMMAND(solve, "solve FILE.json", "least-squares metric solve", run_solve);
//
// `args` are the words after the subcommand's name. A command returns its exit
// code; it may throw scalehp::InputError (exit 2, one line naming the problem)
// or any other exception (exit 1).
#include <string>
#include <vector>

namespace scalehp::cli {

using CommandFn = int (*)(const std::vector<std::string>& args);

struct Command {
  const char* name;
  const char* usage;    // one line: "NAME ARGS..."
  const char* summary;  // one line: what it does
  CommandFn run;
};

bool register_command(const Command& command);
const std::vector<Command>& commands();

// Whether any word is --help or -h: `scalehp infer a.jpg --help` asks for the
// command's help as `scalehp infer --help` does.
bool wants_help(const std::vector<std::string>& args);

// Flushes standard output; where that fails (a full disk, a closed reader), throws
// "could not write standard output: REASON", so that a run stops now rather than after the
// rest of its inputs (a long video: every frame). What is still buffered is dropped, so that
// the exit's own check of standard output is quiet: the failure is said once.
void flush_stdout();

}  // namespace scalehp::cli

#define SCALEHP_COMMAND(name, usage, summary, fn)              \
  static const bool scalehp_registered_##name =                \
      ::scalehp::cli::register_command({#name, usage, summary, fn})
