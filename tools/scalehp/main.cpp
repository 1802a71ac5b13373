// `scalehp`: the command-line front of the engine. Subcommands live in
// cmd_*.cpp and register themselves (command.h).
#include <stdio_ext.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <exception>
#include <new>
#include <string>

#include "backend_cpu.h"
#include "command.h"
#include "error.h"
#include "version.h"
#include "vk_context.h"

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

bool wants_help(const std::vector<std::string>& args) {
  for (const std::string& a : args)
    if (a == "--help" || a == "-h") return true;
  return false;
}

// The options of every command that take no value. `--json=1` is refused by name rather
// than read as `--json` and an input named "1".
static bool is_switch(const std::string& option) {
  for (const char* s : {"--json", "--validation", "--oracle-boxes", "--list", "--help", "--version"})
    if (option == s) return true;
  return false;
}

// `--name=value` as the two words `--name value`, the form ref.py (argparse) and most
// command-line tools take as well; the value may be empty ("needs a value") or hold '='
// itself (`op --in=x=a.npy`). Only a word that starts with "--" is split: `op --in x=a.npy`
// keeps its value whole.
static std::vector<std::string> split_attached_values(const std::vector<std::string>& args) {
  std::vector<std::string> out;
  for (const std::string& a : args) {
    const size_t eq = a.find('=');
    if (a.size() < 3 || a.compare(0, 2, "--") != 0 || eq == std::string::npos || eq == 2) {
      out.push_back(a);
      continue;
    }
    const std::string option = a.substr(0, eq);
    if (is_switch(option)) throw InputError(option + " takes no value, got '" + a + "'");
    out.push_back(option);
    out.push_back(a.substr(eq + 1));
  }
  return out;
}

static void print_usage(std::FILE* to) {
  std::fprintf(to, "scalehp %s: metric hand pose (ScaleHP) on Vulkan\n\nusage: scalehp COMMAND ...\n\n",
               version());
  for (const Command& c : commands()) std::fprintf(to, "  %s\n      %s\n", c.usage, c.summary);
  std::fprintf(to,
               "\nAn option's value is the next word or follows '=' (--K 500,500,320,240 or "
               "--K=500,500,320,240).\n`scalehp COMMAND --help` tells more about one command; "
               "`scalehp --version` prints the version.\n");
}

// Standard output is buffered when it is a file or a pipe, so a full disk or a closed reader
// shows only when the buffer is flushed. A flush that fails says why (errno); a write that
// fails inside printf, when a buffer fills, leaves only the stream's error flag. So the buffer
// holds what the commands print between their flushes (stdout_buffered), and the reason is
// lost only past a megabyte.
static void stdout_buffered() {
  static char buffer[1 << 20];  // glibc's setvbuf ignores the size it is given without one
  if (!isatty(STDOUT_FILENO)) std::setvbuf(stdout, buffer, _IOFBF, sizeof buffer);
}

// The failure of a flush of standard output, or "" when it was written.
static std::string stdout_failure() {
  errno = 0;
  const bool flush_failed = std::fflush(stdout) != 0;
  const int err = flush_failed ? errno : 0;  // after an earlier failure, errno is another call's
  if (!flush_failed && !std::ferror(stdout)) return "";
  return std::string("could not write standard output: ") +
         (err ? std::strerror(err) : "a write to it failed");
}

void flush_stdout() {
  const std::string failure = stdout_failure();
  if (failure.empty()) return;
  __fpurge(stdout);
  std::clearerr(stdout);
  throw Error(failure);
}

// Fails a run whose output was lost (a `scalehp infer --json > out.json` on a full disk must
// not exit 0 with the file cut short).
static int finish_output(const char* name, int rc) {
  const std::string failure = stdout_failure();
  if (failure.empty()) return rc;
  std::fprintf(stderr, "%s: error: %s\n", name, failure.c_str());
  return rc == 0 ? 1 : rc;
}

// The command argv[1] names, or null.
static const Command* find_command(int argc, char** argv) {
  for (const Command& c : commands())
    if (argc >= 2 && !std::strcmp(c.name, argv[1])) return &c;
  return nullptr;
}

static int run(int argc, char** argv) {
  scalehp::keep_freed_memory_for_reuse();  // the CPU backend's temporaries (backend_cpu.h)
  if (argc < 2 || !std::strcmp(argv[1], "--help") || !std::strcmp(argv[1], "-h") ||
      !std::strcmp(argv[1], "help")) {
    print_usage(argc < 2 ? stderr : stdout);
    return argc < 2 ? 2 : 0;
  }
  if (!std::strcmp(argv[1], "--version")) {
    std::printf("scalehp %s\n", scalehp::version());
    return 0;
  }
  if (const Command* command = find_command(argc, argv)) {
    const Command& c = *command;
    std::vector<std::string> args(argv + 2, argv + argc);
    // With the validation layer on (SCALEHP_VALIDATION=1 or a command's --validation), every
    // message is printed as it comes, and a run that printed any fails.
    // (The count is static and the name a literal: a context torn down at exit may still call.)
    static std::atomic<int> messages{0};
    const char* name = c.name;
    scalehp::set_validation_hook([name](const std::string& m) {
      ++messages;
      std::fprintf(stderr, "scalehp %s: Vulkan validation %s\n", name, m.c_str());
    });
    try {
      // A switch's bad value (SCALEHP_VALIDATION=yes) is refused by every command, not only by
      // one that makes a Vulkan context: devices, or infer on the CPU backend, ran without it.
      scalehp::check_environment();
      int rc = c.run(split_attached_values(args));
      if (rc == 0 && messages > 0) {
        std::fprintf(stderr, "scalehp %s: error: the validation layer printed %d message%s (above)\n", c.name,
                     messages.load(), messages == 1 ? "" : "s");
        rc = 1;
      }
      return rc;
    } catch (const scalehp::InputError& e) {
      std::fprintf(stderr, "scalehp %s: %s\n", c.name, scalehp::terminal_text(e.what()).c_str());
      return 2;
    } catch (const std::bad_alloc&) {
      // What a model or image past the machine's memory ends in: said in words, not as
      // "std::bad_alloc".
      std::fprintf(stderr,
                   "scalehp %s: error: out of memory (an allocation failed; a smaller input or model, "
                   "or more memory, is needed)\n",
                   c.name);
      return 1;
    } catch (const std::exception& e) {
      std::fprintf(stderr, "scalehp %s: error: %s\n", c.name, scalehp::terminal_text(e.what()).c_str());
      return 1;
    }
  }
  std::fprintf(stderr, "scalehp: unknown command '%s'\n\n", scalehp::terminal_text(argv[1]).c_str());
  print_usage(stderr);
  return 2;
}

}  // namespace scalehp::cli

int main(int argc, char** argv) {
  using namespace scalehp::cli;
  stdout_buffered();
  const Command* command = find_command(argc, argv);
  const std::string name = command ? std::string("scalehp ") + command->name : "scalehp";
  return finish_output(name.c_str(), run(argc, argv));
}
