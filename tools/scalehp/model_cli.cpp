#include "model_cli.h"

#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <nlohmann/json.hpp>

#include "error.h"
#include "hand_json.h"

namespace scalehp::cli {

std::filesystem::path binary_dir() {
  std::error_code ec;
  const std::filesystem::path exe = std::filesystem::read_symlink("/proc/self/exe", ec);
  return ec ? std::filesystem::path() : exe.parent_path();
}

std::string default_model_path() {
  if (const char* env = std::getenv("SCALEHP_MODEL"); env && *env) return env;
  const char* kName = "scalehp-small.safetensors";
  if (const std::filesystem::path dir = binary_dir(); !dir.empty()) {
    const std::filesystem::path installed =
        (dir / ".." / "share" / "scalehp" / "models" / kName).lexically_normal();
    std::error_code ec;
    if (std::filesystem::exists(installed, ec)) return installed.string();
  }
  return std::string(SCALEHP_MODELS_DIR) + "/" + kName;
}

std::string stdin_path(const std::string& path, const std::string& flag, const char* what) {
  if (path != "-") return path;
  if (isatty(STDIN_FILENO))
    throw InputError(flag + ": standard input is a terminal: pipe the " + what +
                     " into it, or name its file");
  return "/dev/stdin";
}

const char* stream_file_kind(const std::filesystem::file_status& st) {
  namespace fs = std::filesystem;
  return fs::is_fifo(st)                                      ? "a FIFO"
         : fs::is_socket(st)                                  ? "a socket"
         : fs::is_block_file(st) || fs::is_character_file(st) ? "a device"
                                                              : nullptr;
}

void check_one_stdin(bool first, const std::string& first_flag, bool second, const std::string& second_flag) {
  if (first && second)
    throw InputError(first_flag + " and " + second_flag + " would both read standard input: name one's file");
}

std::shared_ptr<Model> open_model(const std::string& path) {
  if (path == "-") return Model::load(stdin_path(path, "--model -", "model"));
  const std::string p = path.empty() ? default_model_path() : path;
  const char* env = std::getenv("SCALEHP_MODEL");
  const bool from_env = path.empty() && env && *env;  // the user's file, not the bundled one
  if (path.empty() && !std::ifstream(p)) {
    const int err = errno;
    if (from_env)
      throw InputError("SCALEHP_MODEL=" + p + ": cannot open the model file: " + std::strerror(err) +
                       " (pass --model FILE, or unset SCALEHP_MODEL for the bundled model)");
    throw InputError("the bundled model " + p + " is missing; pass --model FILE (or set SCALEHP_MODEL)");
  }
  if (!from_env) return Model::load(p);
  try {  // what is wrong with the file, said of where it came from ("/tmp: is a directory")
    return Model::load(p);
  } catch (const InputError& e) {
    throw InputError("SCALEHP_MODEL=" + std::string(e.what()));
  }
}

std::string trim_blanks(const std::string& text) {
  const size_t first = text.find_first_not_of(" \t"), last = text.find_last_not_of(" \t");
  return first == std::string::npos ? "" : text.substr(first, last - first + 1);
}

bool parse_decimal(const std::string& text, double* x) {
  const std::string t = trim_blanks(text);
  if (t.empty()) return false;
  size_t i = t[0] == '+' || t[0] == '-' ? 1 : 0;
  std::string word = t.substr(i);
  std::transform(word.begin(), word.end(), word.begin(),
                 [](unsigned char c) { return char(std::tolower(c)); });
  if (word != "inf" && word != "infinity" && word != "nan") {  // else [digits][.digits][e[+-]digits]
    const auto digits = [&] {
      const size_t from = i;
      while (i < t.size() && t[i] >= '0' && t[i] <= '9') ++i;
      return i - from;
    };
    size_t n = digits();
    if (i < t.size() && t[i] == '.') {
      ++i;
      n += digits();
    }
    if (n == 0) return false;
    if (i < t.size() && (t[i] == 'e' || t[i] == 'E')) {
      ++i;
      if (i < t.size() && (t[i] == '+' || t[i] == '-')) ++i;
      if (digits() == 0) return false;
    }
    if (i != t.size()) return false;
  }
  // strtod, as Python's float does: 1e999 is inf, 1e-999 is 0. The tool never
  // sets a locale, so its decimal point is the "C" locale's.
  *x = std::strtod(t.c_str(), nullptr);
  return true;
}

Intrinsics<double> parse_K(const std::string& text) {
  std::vector<double> v;
  size_t pos = 0;
  while (pos <= text.size()) {
    const size_t comma = text.find(',', pos);
    const std::string part = text.substr(pos, comma == std::string::npos ? std::string::npos : comma - pos);
    double x = 0;
    if (!parse_decimal(part, &x))
      throw InputError("--K must be fx,fy,cx,cy (four numbers), got '" + text + "'");
    v.push_back(x);
    if (comma == std::string::npos) break;
    pos = comma + 1;
  }
  if (v.size() != 4) throw InputError("--K must be fx,fy,cx,cy (four numbers), got '" + text + "'");
  for (double x : v)
    if (!std::isfinite(x)) throw InputError("--K must hold finite numbers, got '" + text + "'");
  return {v[0], v[1], v[2], v[3]};
}

double parse_number(const std::string& flag, const std::string& text) {
  double x = 0;
  if (!parse_decimal(text, &x) || !std::isfinite(x))
    throw InputError(flag + " needs a finite number, got '" + text + "'");
  return x;
}

long parse_count(const std::string& flag, const std::string& text, long least, long most) {
  // [+-] ASCII digits, spaces or tabs around them, as ref.py's int_at_least reads a count:
  // "5.0" and "1e1" are not counts in either tool.
  const std::string t = trim_blanks(text);
  const size_t sign = !t.empty() && (t[0] == '+' || t[0] == '-') ? 1 : 0;
  const bool digits = t.size() > sign && std::all_of(t.begin() + long(sign), t.end(),
                                                     [](char c) { return c >= '0' && c <= '9'; });
  // Past 10^15 a count is refused, in ref.py as here; 16 digits still fit a long.
  const std::string body = digits ? t.substr(std::min(t.find_first_not_of('0', sign), t.size())) : "";
  const bool huge =
      digits && t[0] != '-' && (body.size() > 16 || std::strtol(body.c_str(), nullptr, 10) > kMostCount);
  const long v = digits && !huge ? std::strtol(t.c_str(), nullptr, 10) : 0;
  if (huge || v > most)
    throw InputError(flag + " needs a whole number <= " + std::to_string(most) + ", got '" + text + "'");
  if (!digits || v < least)
    throw InputError(flag + " needs a whole number >= " + std::to_string(least) + ", got '" + text + "'");
  return v;
}

double parse_score(const std::string& flag, const std::string& text) {
  const double x = parse_number(flag, text);
  if (x < 0 || x >= 1) throw InputError(flag + " needs a score in [0, 1), got '" + text + "'");
  return x;
}

std::vector<Intrinsics<double>> read_K_json(const std::string& path) {
  const nlohmann::json doc = json_io::load_file(path);
  // A matrix (rows of anything but lists) of any size is one K, its size and entries then
  // checked: a 2x3 one was read as a list of Ks, "[0][0]: expected 3 numbers, got number",
  // and one with "200" for fx as "[0][0]: expected 3 numbers, got string".
  const bool single =
      doc.is_array() && !doc.empty() && doc[0].is_array() && !doc[0].empty() && !doc[0][0].is_array();
  if (single) return {json_io::intrinsics(doc, path, "")};
  return json_io::load_K_list(path);
}

Intrinsics<double> one_image_K(const ParsedArgs& a, int width, int height) {
  if (a.has("--K") && a.has("--K-json")) throw InputError("give --K or --K-json, not both");
  if (a.has("--K")) return parse_K(a.get("--K"));
  if (a.has("--K-json")) {
    const std::vector<Intrinsics<double>> Ks = read_K_json(a.get("--K-json"));
    if (Ks.size() != 1)
      throw InputError(a.get("--K-json") + ": holds " + std::to_string(Ks.size()) +
                       " intrinsics; this command runs one image");
    return Ks[0];
  }
  const double L = std::max(width, height);
  return {L, L, (width - 1) / 2.0, (height - 1) / 2.0};
}

void refuse_device_on_cpu(const std::string& backend, const std::string& device) {
  if (backend == "cpu" && !device.empty())
    throw InputError("--device picks a Vulkan device, and --backend cpu runs on none");
}

std::unique_ptr<Engine> make_engine(std::shared_ptr<Model> model, const EngineOptions& options, bool quiet) {
  refuse_device_on_cpu(options.backend, options.device);
  auto e = std::make_unique<Engine>(std::move(model), options);
  if (!quiet) std::fprintf(stderr, "backend: %s\n", e->description().c_str());
  return e;
}

const std::string& option_value(const std::vector<std::string>& args, size_t* i) {
  const std::string& option = args[*i];
  if (*i + 1 >= args.size()) throw InputError(option + " needs a value");
  if (args[*i + 1].empty()) throw InputError(option + " needs a value, got an empty one");
  // `--model --json` read "--json" as the model file; no value of ours starts so
  // (a file that does is ./--json).
  if (args[*i + 1].size() > 2 && args[*i + 1].compare(0, 2, "--") == 0)
    throw InputError(option + " needs a value, got the option " + args[*i + 1]);
  return args[++*i];
}

ParsedArgs parse_args(const std::vector<std::string>& args, const std::vector<std::string>& value_flags,
                      const std::vector<std::string>& switches, const std::string& command) {
  ParsedArgs p;
  auto is = [](const std::vector<std::string>& list, const std::string& s) {
    for (const auto& x : list)
      if (x == s) return true;
    return false;
  };
  for (size_t i = 0; i < args.size(); ++i) {
    const std::string& a = args[i];
    if (is(value_flags, a)) {
      p.values[a] = option_value(args, &i);
    } else if (is(switches, a)) {
      p.switches[a] = true;
    } else if (a.size() > 1 && a[0] == '-' && !(a.size() > 1 && (std::isdigit(a[1]) || a[1] == '.'))) {
      throw InputError("unknown option '" + a + "' (see scalehp " + command + " --help)");
    } else {
      if (a.empty())
        throw InputError("an empty argument where a file was expected (see scalehp " + command + " --help)");
      p.positional.push_back(a);
    }
  }
  return p;
}

}  // namespace scalehp::cli
