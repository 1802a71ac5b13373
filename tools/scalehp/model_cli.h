#pragma once
// What the commands that run the model share: the default model, intrinsics
// from the command line, the backend choice (said on stderr), and the options
// parser they all use.
#include <filesystem>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "scalehp.h"

namespace scalehp::cli {

// The scalehp binary's folder, from /proc/self/exe (empty when it cannot be read).
std::filesystem::path binary_dir();
// $SCALEHP_MODEL, else the bundled scalehp-small.safetensors: under ../share/scalehp/models
// beside an installed binary, else in the source tree's models/ (a binary of the build tree).
std::string default_model_path();
// Loads `path` (or the default when empty); a missing default says how to pass one.
// "-" is standard input, as stdin_path takes it.
std::shared_ptr<Model> open_model(const std::string& path);

// `path`, or /dev/stdin for "-": standard input, refused where it is a terminal (the run would
// wait for a file to be typed) in ref.py's words: "FLAG: standard input is a terminal: pipe
// the WHAT into it, or name its file". `flag` names where the "-" was given ("--image -").
std::string stdin_path(const std::string& path, const std::string& flag, const char* what);

// "a FIFO", "a socket" or "a device" for a file of such a status, whose reading may wait for a
// writer that never comes or never end; nullptr for any other (a file, a folder, none).
const char* stream_file_kind(const std::filesystem::file_status& st);

// Refuses two inputs that would both read standard input ("IMAGE -", "--model -").
void check_one_stdin(bool first, const std::string& first_flag, bool second, const std::string& second_flag);

// `text` without the spaces and tabs around it, which every number on the command line
// may have (in both tools).
std::string trim_blanks(const std::string& text);

// A number as both tools read one from the command line (ref.py's `decimal`):
// [+-] digits [. digits] [e [+-] digits], or inf, infinity, nan (any case), with
// spaces or tabs around it allowed, in the "C" locale's terms whatever the
// process's. Hex, digit separators and other scripts' digits are refused.
bool parse_decimal(const std::string& text, double* x);

// "fx,fy,cx,cy" (four finite numbers).
Intrinsics<double> parse_K(const std::string& text);
// The value of option `flag`: a finite number; a whole number >= `least` (ASCII
// digits, at most 10^15); a score threshold in [0, 1). Anything else is an
// InputError naming the flag.
double parse_number(const std::string& flag, const std::string& text);
// The largest count the grammar takes, in ref.py as here. `most` bounds a count that sizes work
// (a run's repetitions) below it.
constexpr long kMostCount = 1000000000000000;
long parse_count(const std::string& flag, const std::string& text, long least, long most = kMostCount);
double parse_score(const std::string& flag, const std::string& text);
// A 3×3 matrix, or a list of them (one per image, in input order).
std::vector<Intrinsics<double>> read_K_json(const std::string& path);

struct ParsedArgs;
// The intrinsics of one width x height image, for the commands that run one:
// --K, else --K-json (one 3×3 matrix), else fx = fy = the long edge with the
// principal point at the centre. Both options at once is an InputError.
Intrinsics<double> one_image_K(const ParsedArgs& a, int width, int height);

// --device with --backend cpu is refused: it was taken without a word, as if a
// device had been chosen.
void refuse_device_on_cpu(const std::string& backend, const std::string& device);

// Builds the engine and says on stderr which backend runs (and why).
std::unique_ptr<Engine> make_engine(std::shared_ptr<Model> model, const EngineOptions& options, bool quiet = false);

// --flag VALUE / --switch parsing: `value_flags` take a value, `switches` do
// not; everything else is positional. Unknown flags are InputErrors.
struct ParsedArgs {
  std::map<std::string, std::string> values;
  std::map<std::string, bool> switches;
  std::vector<std::string> positional;
  bool has(const std::string& f) const { return values.count(f) != 0; }
  std::string get(const std::string& f, const std::string& fallback = "") const {
    auto it = values.find(f);
    return it == values.end() ? fallback : it->second;
  }
  bool on(const std::string& s) const { return switches.count(s) != 0; }
};
// args[*i + 1], the value of the option args[*i], with *i moved onto it. InputError "OPTION needs a
// value" where there is none, and where it is empty: it would read as the option left out (the
// bundled model, no --out).
const std::string& option_value(const std::vector<std::string>& args, size_t* i);

ParsedArgs parse_args(const std::vector<std::string>& args, const std::vector<std::string>& value_flags,
                      const std::vector<std::string>& switches, const std::string& command);

// `scalehp bench --model FILE --image IMG` (tools/scalehp/bench_model.cpp).
int bench_model(const std::vector<std::string>& args);

}  // namespace scalehp::cli
