// `scalehp op`: runs one registered op on .npy inputs, on Vulkan or the CPU
// reference, and writes the output(s) as .npy.
#include <cstdio>
#include <filesystem>
#include <map>
#include <memory>

#include "backend_cpu.h"
#include "backend_vulkan.h"
#include "command.h"
#include "error.h"
#include "model_cli.h"
#include "npy.h"
#include "op.h"

namespace {

using namespace scalehp;

void print_op(const OpDef* d) {
  std::printf("%s: %s\n", d->name.c_str(), d->summary.c_str());
  for (const InputSpec& in : d->inputs)
    std::printf("    in   %-10s [%s] %s%s\n", in.name.c_str(), in.shape.c_str(), dtype_name(in.dtype),
                in.optional ? " (optional)" : "");
  for (const AttrSpec& a : d->attrs)
    std::printf("    attr %-10s %s%s%s\n", a.name.c_str(), a.doc.c_str(),
                a.default_value.empty() ? "" : ", default ", a.default_value.c_str());
  for (size_t i = 0; i < d->outputs.size(); ++i) std::printf("    out  %s\n", d->outputs[i].c_str());
}

void print_list() {
  for (const OpDef* d : all_ops()) print_op(d);
}

std::pair<std::string, std::string> key_value(const std::string& s, const char* flag) {
  size_t eq = s.find('=');
  if (eq == std::string::npos || eq == 0)
    throw InputError(std::string(flag) + " expects KEY=VALUE, got '" + s + "'");
  return {s.substr(0, eq), s.substr(eq + 1)};
}

const char* kUsage =
    "usage: scalehp op NAME [--backend vulkan|cpu] --in KEY=FILE.npy ... [--attr KEY=VALUE ...] --out "
    "FILE.npy\n"
    "       scalehp op --list\n\n"
    "Runs one op on .npy inputs (float32; int32/int64 where an input is an index or shape) and writes\n"
    "its output: --out FILE.npy or --out NAME=FILE.npy, one per output for ops with several, on\n"
    "--backend vulkan (the default) or cpu, its Eigen reference. Each input, attribute and output\n"
    "is given once. --device picks the Vulkan device (index or name substring); --validation\n"
    "turns the Khronos validation layer on (as SCALEHP_VALIDATION=1 does) and fails on any message.\n";

int run_op(const std::vector<std::string>& args) {
  if (args.empty()) throw InputError("missing op name (scalehp op --list shows them)");
  if (args[0] == "--help" || args[0] == "-h") {
    std::printf("%s", kUsage);
    return 0;
  }
  if (args[0] == "--list") {
    print_list();
    return 0;
  }
  const OpDef& def = get_op(args[0]);
  if (cli::wants_help(args)) {  // one op's inputs and attributes
    print_op(&def);
    std::printf("\n%s", kUsage);
    return 0;
  }
  std::string backend = "vulkan", device;
  bool validation = false;
  std::map<std::string, std::string> ins, outs;
  Attrs attrs;
  for (size_t i = 1; i < args.size(); ++i) {
    const std::string& a = args[i];
    auto value = [&]() -> const std::string& { return cli::option_value(args, &i); };
    if (a == "--backend") {
      backend = value();
    } else if (a == "--device") {
      device = value();
    } else if (a == "--validation") {
      validation = true;
    } else if (a == "--in") {
      auto [k, v] = key_value(value(), "--in");
      if (!ins.emplace(k, v).second) throw InputError("--in " + k + " is given twice");
    } else if (a == "--attr") {
      auto [k, v] = key_value(value(), "--attr");
      if (attrs.has(k)) throw InputError("--attr " + k + " is given twice");
      attrs.set(k, v);
    } else if (a == "--out") {
      // NAME=FILE, or FILE for the first output: a one-output op's NAME= is taken as
      // well (its file was named "y=o.npy"), and a FILE whose name holds '=' still is one.
      const std::string& v = value();
      const size_t eq = v.find('=');
      const bool named =
          eq != std::string::npos && (def.outputs.size() > 1 || v.compare(0, eq, def.outputs[0]) == 0);
      const std::string k = named ? v.substr(0, eq) : def.outputs[0];
      const std::string file = named ? v.substr(eq + 1) : v;
      // "--out y=" said "cannot write :", and "--out -" made a file named "-".
      if (file.empty()) throw InputError("--out " + v + " names no file");
      if (file == "-") throw InputError("--out " + v + ": op writes .npy files, not standard output");
      // A folder that is not there is the command's mistake (exit 2), found before the op runs;
      // it was "cannot write" after it, exit 1, as a full disk is.
      const std::filesystem::path folder = std::filesystem::path(file).parent_path();
      std::error_code ec;
      if (!folder.empty() && !std::filesystem::is_directory(folder, ec))
        throw InputError(
            "--out " + v + ": " + folder.string() +
            (std::filesystem::exists(folder, ec) ? " is not a directory" : ": no such directory"));
      if (!outs.emplace(k, file).second)
        throw InputError("--out " + k + " is given twice" +
                         (def.outputs.size() > 1 ? "" : " (" + def.name + " has one output)"));
    } else {
      throw InputError("unexpected argument '" + a + "' (see scalehp op --help)");
    }
  }
  if (backend != "vulkan" && backend != "cpu")
    throw InputError("--backend must be vulkan or cpu, not '" + backend + "'");
  for (const auto& [k, v] : ins) {
    bool known = false;
    for (const InputSpec& s : def.inputs) known = known || s.name == k;
    if (!known) throw InputError(def.name + " has no input named '" + k + "' (scalehp op --list)");
  }
  if (outs.empty()) throw InputError("--out FILE.npy is required");
  for (const auto& [k, v] : outs) {
    bool known = false;
    for (const std::string& o : def.outputs) known = known || o == k;
    if (!known) throw InputError(def.name + " has no output named '" + k + "'");
  }

  Graph g;
  std::vector<TensorId> ids;
  std::map<std::string, HostTensor> values;
  for (const InputSpec& s : def.inputs) {
    auto it = ins.find(s.name);
    if (it == ins.end()) {
      if (!s.optional)
        throw InputError(def.name + ": input " + s.name + " [" + s.shape + "] is missing (--in " + s.name +
                         "=FILE.npy)");
      ids.push_back(kNoTensor);
      continue;
    }
    std::string stored;
    HostTensor t = read_npy(it->second, "input " + s.name, &stored);
    // Said of the file's own dtype: an int64 file is read as int32, and was called so.
    if (t.dtype != s.dtype)
      throw InputError(def.name + ": input " + s.name + " is " + stored + ", expected " +
                       dtype_name(s.dtype));
    ids.push_back(g.input(s.name, t.shape, t.dtype));
    values[s.name] = std::move(t);
  }
  // The graph and the Vulkan backend name the node an error is in ("node out: linear: act=frob
  // is not one of none|relu|gelu", "node out (inverse_sigmoid): ..."); here the graph is the
  // one op the user named.
  auto unnamed = [&](const InputError& e) {
    std::string what = e.what();
    for (const std::string& node : {std::string("node out: "), "node out (" + def.name + "): "})
      if (what.compare(0, node.size(), node) == 0) what = what.substr(node.size());
    return InputError(what);
  };
  std::vector<TensorId> out_ids;
  try {
    out_ids = g.add(def.name, ids, attrs, "out");
  } catch (const InputError& e) {
    throw unnamed(e);
  }
  for (TensorId t : out_ids) g.keep(t);

  std::unique_ptr<Context> ctx;
  std::unique_ptr<Backend> b;
  if (backend == "cpu") {
    cli::refuse_device_on_cpu(backend, device);
    b = std::make_unique<CpuBackend>(g);
  } else {
    ContextOptions o;
    o.device = device;
    if (validation) o.validation = 1;
    ctx = std::make_unique<Context>(o);
    VulkanOptions vo;
    vo.views = false;  // run the op's kernel, also for a view op (reshape, slice)
    b = std::make_unique<VulkanBackend>(*ctx, g, vo);
  }
  try {
    for (auto& [k, v] : values) b->set_input(k, v);  // checks indices and level shapes
    b->run();
  } catch (const InputError& e) {
    throw unnamed(e);
  }
  for (size_t i = 0; i < def.outputs.size(); ++i) {
    auto it = outs.find(def.outputs[i]);
    if (it == outs.end()) continue;
    write_npy(it->second, b->read(g.tensor(out_ids[i]).name));
  }
  return 0;  // main fails a run whose validation layer printed anything
}

}  // namespace

SCALEHP_COMMAND(op, "op NAME [--backend vulkan|cpu] --in KEY=FILE.npy ... --out FILE.npy",
                "run one op on .npy inputs (op --list: every op)", run_op);
