// The `scalehp` tool's op, devices subcommands and the .npy reader/writer.
#include <gtest/gtest.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cctype>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>
#include <sstream>
#include <string>
#include <thread>

#include "cli_fixture.h"
#include "error.h"
#include "file_bytes.h"
#include "npy.h"
#include "op_harness.h"

using scalehp::HostTensor;

namespace {

// The .npy tests only need the per-test directory.
class Npy : public scalehp::test::CliTest {};

class Cli : public scalehp::test::CliTest {
 protected:
  // The exit code of build/scalehp `args`; `out` gets its stdout, then its stderr.
  int run(const std::string& args, std::string* out = nullptr) const {
    const scalehp::test::CliRun r = CliTest::run(args);
    if (out) *out = r.out + r.err;
    return r.rc;
  }
};

// A .npy header alone, as NumPy writes one; a test appends the data, or leaves it out as a
// hostile or damaged file does.
void write_npy_header(const std::string& path, const std::string& dict) {
  std::string header = dict;
  const size_t whole = (10 + header.size() + 1 + 63) / 64 * 64;  // as NumPy pads: to 64 bytes
  header.append(whole - 10 - header.size() - 1, ' ');
  header += '\n';
  std::ofstream f(path, std::ios::binary);
  f.write("\x93NUMPY\x01\x00", 8);
  const char len[2] = {char(header.size()), 0};
  f.write(len, 2);
  f << header;
}

long max_rss_kib() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_maxrss;
}

}  // namespace

TEST_F(Npy, RoundTripsFloatAndIntAndReadsInt64) {
  std::mt19937 rng(5);
  HostTensor a = scalehp::test::random_tensor({3, 1, 7}, rng);
  scalehp::write_npy(path("a.npy"), a);
  HostTensor b = scalehp::read_npy(path("a.npy"));
  EXPECT_EQ(b.shape, a.shape);
  EXPECT_EQ(b.bytes, a.bytes);
  HostTensor i({4}, scalehp::DType::I32);
  for (int k = 0; k < 4; ++k) i.i32()[k] = k * 1000 - 7;
  scalehp::write_npy(path("i.npy"), i);
  EXPECT_EQ(scalehp::read_npy(path("i.npy")).bytes, i.bytes);
  // An int64 file as NumPy writes it (np.arange(3) on Linux).
  write_npy_header(path("l.npy"), "{'descr': '<i8', 'fortran_order': False, 'shape': (3,), }");
  int64_t v[3] = {0, 1, 2147483647};
  std::ofstream(path("l.npy"), std::ios::binary | std::ios::app).write(reinterpret_cast<char*>(v), sizeof v);
  HostTensor l = scalehp::read_npy(path("l.npy"));
  EXPECT_EQ(l.dtype, scalehp::DType::I32);
  EXPECT_EQ(l.i32()[2], 2147483647);
}

// write_npy wrote whatever bytes a tensor held under its shape: a default HostTensor (shape [],
// no bytes) or one whose shape was changed after it was made gave a file read_npy refuses.
TEST_F(Npy, ATensorWhoseBytesDoNotFillItsShapeIsNotWritten) {
  HostTensor t({4});
  t.shape = {1000};
  EXPECT_THROW(scalehp::write_npy(path("m.npy"), t), scalehp::Error);
  try {
    scalehp::write_npy(path("e.npy"), HostTensor());
    ADD_FAILURE() << "an empty tensor was written";
  } catch (const scalehp::Error& e) {
    EXPECT_EQ(std::string(e.what()),
              path("e.npy") + ": a tensor of shape [] needs 4 bytes, and this one holds 0");
  }
  EXPECT_FALSE(std::filesystem::exists(path("m.npy")) || std::filesystem::exists(path("e.npy")));
}

// A shape whose element count overflows int64 made a tensor of 0 elements (signed overflow).
TEST(Tensor, AShapeTooLargeToCountIsAnError) {
  EXPECT_THROW(scalehp::numel({int64_t(1) << 40, int64_t(1) << 40}), scalehp::Error);
  EXPECT_THROW(HostTensor({int64_t(1) << 62, 4}), scalehp::Error);
  EXPECT_EQ(scalehp::numel({int64_t(1) << 31, int64_t(1) << 31}), int64_t(1) << 62);
  EXPECT_EQ(scalehp::numel({}), 1);
}

TEST_F(Npy, BadFilesAreInputErrorsNamingTheInput) {
  std::ofstream(path("junk.npy")) << "not numpy";
  try {
    scalehp::read_npy(path("junk.npy"), "input x");
    FAIL();
  } catch (const scalehp::InputError& e) {
    EXPECT_NE(std::string(e.what()).find("input x"), std::string::npos);
  }
  HostTensor a({10});
  scalehp::write_npy(path("trunc.npy"), a);
  std::string s;
  {
    std::ifstream f(path("trunc.npy"), std::ios::binary);
    s.assign((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  }
  std::ofstream(path("trunc.npy"), std::ios::binary) << s.substr(0, s.size() - 8);
  EXPECT_THROW(scalehp::read_npy(path("trunc.npy")), scalehp::InputError);
  EXPECT_THROW(scalehp::read_npy(path("does_not_exist.npy")), scalehp::InputError);
  // A directory read as "not a .npy file (bad magic)".
  std::filesystem::create_directory(path("dir.npy"));
  try {
    scalehp::read_npy(path("dir.npy"), "input x");
    FAIL();
  } catch (const scalehp::InputError& e) {
    EXPECT_EQ(std::string(e.what()), "input x (" + path("dir.npy") + "): is a directory, not a .npy file");
  }
}

// A 128-byte file whose header claims 2e9 float32 elements allocated and zeroed 8 GB (16 GB
// as int64) before the short read refused it; the file's length is checked first. A
// fortran_order that is neither True nor False (1) was read as C order, and an array of 33
// dimensions was read (its output then not loadable by NumPy).
TEST_F(Npy, AHeaderIsCheckedAgainstTheFileBeforeAnyAllocation) {
  for (const char* descr : {"<f4", "<i8"}) {
    write_npy_header(path("huge.npy"), std::string("{'descr': '") + descr +
                                           "', 'fortran_order': False, 'shape': (2000000000,), }");
    const long before = max_rss_kib();
    try {
      scalehp::read_npy(path("huge.npy"), "input x");
      ADD_FAILURE() << descr;
    } catch (const scalehp::InputError& e) {
      EXPECT_EQ(std::string(e.what()),
                "input x (" + path("huge.npy") + "): file is shorter than its shape [2000000000] needs");
    }
    EXPECT_LT(max_rss_kib() - before, 256L * 1024) << descr << ": the peak grew by more than 256 MiB";
  }
  std::string dims = "(";
  for (int d = 0; d < 33; ++d) dims += "1,";
  write_npy_header(path("dims.npy"), "{'descr': '<f4', 'fortran_order': False, 'shape': " + dims + "), }");
  try {
    scalehp::read_npy(path("dims.npy"));
    ADD_FAILURE();
  } catch (const scalehp::InputError& e) {
    EXPECT_EQ(std::string(e.what()), path("dims.npy") + ": has 33 dimensions, more than NumPy's 32");
  }
  write_npy_header(path("order.npy"), "{'descr': '<f4', 'fortran_order': 1, 'shape': (0,), }");
  try {
    scalehp::read_npy(path("order.npy"));
    ADD_FAILURE();
  } catch (const scalehp::InputError& e) {
    EXPECT_EQ(std::string(e.what()),
              path("order.npy") + ": .npy header's fortran_order is '1', expected True or False");
  }
}

// The header is read as NumPy reads it: a header with no closing brace, a key NumPy does not
// write, 'shape': (12) (the number 12, not a tuple) and a key given twice (where NumPy takes
// the last, and this reader took the first) were all read. Headers NumPy writes still are.
TEST_F(Npy, AHeaderIsReadAsNumPyReadsIt) {
  const std::string f = path("h.npy");
  for (const auto& [dict, said] : std::vector<std::pair<std::string, std::string>>{
           {"{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), ", ": malformed .npy header"},
           {"{'descr': '<f4', 'fortran_order': False, 'shape': (12,), 'x': 1, }",
            ": .npy header has a key 'x' NumPy does not write"},
           {"{'descr': '<f4', 'fortran_order': False, 'shape': (12), }",
            ": bad shape (12) in .npy header (a tuple of one size is (12,))"},
           {"{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), 'shape': (12,), }",
            ": .npy header gives 'shape' twice"},
           {"{'descr': '<f4', 'fortran_order': False, 'shape': 12, }", ": malformed shape in .npy header"},
           {"{'descr': '<f4', 'fortran_order': False, 'shape': (3 4), }", ": bad shape (3 4) in .npy header"},
           {"{'descr': '<f4', 'fortran_order': False, 'shape': (-3,), }", ": bad shape (-3,) in .npy header"},
           {"{'descr': '<f4', 'shape': (12,), }", ": .npy header has no 'fortran_order'"},
           {"{'descr': '<f4', 'fortran_order': False, 'shape': (12,), } x",
            ": malformed .npy header (text after its closing brace)"},
       }) {
    write_npy_header(f, dict);
    std::ofstream(f, std::ios::app).write(std::string(48, '\0').data(), 48);
    try {
      scalehp::read_npy(f);
      ADD_FAILURE() << dict;
    } catch (const scalehp::InputError& e) {
      EXPECT_EQ(std::string(e.what()), f + said) << dict;
    }
  }
  for (const auto& [dict, shape] : std::vector<std::pair<std::string, scalehp::Shape>>{
           {"{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), }", {3, 4}},
           {"{'descr': '<f4', 'fortran_order': False, 'shape': (12,), }", {12}},
           {"{'descr': '<f4', 'fortran_order': False, 'shape': (), }", {}},
           {"{'shape': (2, 6), 'fortran_order': False, 'descr': '<f4'}", {2, 6}},  // any order, no last comma
           {"{\"descr\": \"<f4\", \"fortran_order\": False, \"shape\": (4, 3)}", {4, 3}}}) {
    write_npy_header(f, dict);
    std::ofstream(f, std::ios::app).write(std::string(48, '\0').data(), 48);
    EXPECT_EQ(scalehp::read_npy(f).shape, shape) << dict;
  }
}

// write_npy writes through write_file_bytes: a file replaced whole, no temporary left, and a
// failure that names the file and the system's reason.
TEST_F(Npy, WritesReplaceTheFileWholeAndFailuresSayWhy) {
  std::mt19937 rng(3);
  std::ofstream(path("x.npy")) << "an older, longer file than the array it is replaced with";
  const HostTensor t = scalehp::test::random_tensor({2, 3}, rng);
  scalehp::write_npy(path("x.npy"), t);
  const HostTensor back = scalehp::read_npy(path("x.npy"));
  EXPECT_EQ(back.shape, t.shape);
  EXPECT_EQ(std::memcmp(back.bytes.data(), t.bytes.data(), t.bytes.size()), 0);
  int files = 0;
  for (const auto& e : std::filesystem::directory_iterator(dir_))
    files += e.path().filename() != "stdout" && e.path().filename() != "stderr";
  EXPECT_EQ(files, 1) << "a temporary was left beside x.npy";
  try {
    scalehp::write_npy(path("no/such/dir/y.npy"), t);
    ADD_FAILURE() << "no error";
  } catch (const scalehp::Error& e) {
    EXPECT_EQ(std::string(e.what()),
              "cannot write " + path("no/such/dir/y.npy") + ": No such file or directory");
  }
}

// A write killed midway left its named temporary (DEST.tmp-PID-N) beside the destination,
// as big as what it had written: a `scalehp op ... --out` or a pipeline cache stopped by
// Ctrl-C or a kill. The bytes now go to a file with no name until they are whole.
TEST_F(Npy, AWriteKilledMidwayLeavesNothingBehind) {
  namespace fs = std::filesystem;
  const std::string dir = path("killed");
  const std::string dest = dir + "/big.bin";
  fs::create_directories(dir);
  std::ofstream(dest) << "the file a finished write would replace";
  for (size_t mb = 256; mb <= 1024; mb *= 2) {
    const std::vector<char> bytes(mb << 20, 'x');
    const pid_t child = ::fork();
    ASSERT_GE(child, 0);
    if (child == 0) {
      try {
        scalehp::write_file_bytes(dest, bytes.data(), bytes.size());
      } catch (...) {
        ::_exit(3);
      }
      ::_exit(0);
    }
    // Killed once it has a file open in the directory: the write has begun.
    const std::string fds = "/proc/" + std::to_string(child) + "/fd";
    bool writing = false;
    for (int tries = 0; tries < 20000 && !writing; ++tries) {
      std::error_code ec;
      for (const auto& e : fs::directory_iterator(fds, ec))
        writing |= fs::read_symlink(e.path(), ec).string().rfind(dir + "/", 0) == 0;
      if (!writing) ::usleep(100);
    }
    ::kill(child, SIGKILL);
    int status = 0;
    ASSERT_EQ(::waitpid(child, &status, 0), child);
    if (!WIFSIGNALED(status)) continue;  // it finished first: again, with more to write
    std::vector<std::string> left;
    for (const auto& e : fs::directory_iterator(dir)) left.push_back(e.path().filename().string());
    EXPECT_EQ(left, std::vector<std::string>{"big.bin"})
        << "a write killed after it began left a file behind";
    EXPECT_EQ(scalehp::test::slurp(dest), "the file a finished write would replace");
    return;
  }
  GTEST_SKIP() << "every write finished before it could be killed";
}

// A link is written through, and a path that is not a file (a pipe, as /dev/stdout
// may be) is written as it is: the rename that makes a write whole had replaced
// the link, and as root `scalehp op ... --out /dev/stdout` would have replaced
// /dev/stdout itself.
TEST_F(Npy, WritesGoThroughLinksAndIntoPipes) {
  std::mt19937 rng(4);
  const HostTensor t = scalehp::test::random_tensor({3, 5}, rng);
  scalehp::write_npy(path("plain.npy"), t);
  const std::string want = scalehp::test::slurp(path("plain.npy"));
  std::ofstream(path("target.npy")) << "the file the link names";
  std::filesystem::create_symlink(path("target.npy"), path("link.npy"));
  scalehp::write_npy(path("link.npy"), t);
  EXPECT_TRUE(std::filesystem::is_symlink(path("link.npy")));
  EXPECT_EQ(scalehp::test::slurp(path("target.npy")), want);
  ASSERT_EQ(::mkfifo(path("fifo").c_str(), 0600), 0);
  std::string got;
  std::thread reader([&] { got = scalehp::test::slurp(path("fifo")); });
  try {
    scalehp::write_npy(path("fifo"), t);
  } catch (...) {
    std::ofstream{path("fifo")};  // the reader waits for a writer
    reader.join();
    throw;
  }
  reader.join();
  EXPECT_EQ(got, want);
  EXPECT_EQ(std::filesystem::status(path("fifo")).type(), std::filesystem::file_type::fifo);
  int files = 0;
  for (const auto& e : std::filesystem::directory_iterator(dir_))
    files += e.path().string().find(".tmp-") != std::string::npos;
  EXPECT_EQ(files, 0) << "a temporary was left";
}

TEST_F(Cli, OpListShowsEveryOpWithInputsAndAttributes) {
  std::string out;
  ASSERT_EQ(run("op --list", &out), 0);
  for (const char* s : {"linear:", "layernorm:", "softmax:", "add:", "mul:", "sigmoid:", "inverse_sigmoid:",
                        "relu:", "gelu:", "exp:", "attr act", "in   w"})
    EXPECT_NE(out.find(s), std::string::npos) << s;
}

// `op NAME --help` shows that op's entry of the list, not "unexpected argument".
TEST_F(Cli, OpHelpShowsTheOnesInputs) {
  std::string out;
  ASSERT_EQ(run("op gather_rows --help", &out), 0) << out;
  EXPECT_EQ(out.rfind("gather_rows: ", 0), 0u) << out;
  for (const char* s : {"    in   x ", "    in   idx ", "usage: scalehp op NAME"})
    EXPECT_NE(out.find(s), std::string::npos) << s << " in " << out;
  EXPECT_EQ(out.find("linear:"), std::string::npos) << out;  // only the one op
}

// bench ops checks every case's Vulkan outputs against the CPU backend's and
// says so per case and in all; here on two small ops' cases.
TEST_F(Cli, BenchOpsComparesEachCaseWithTheCpuBackend) {
  std::string out;
  ASSERT_EQ(run("bench ops --filter groupnorm --only ops --reps 3", &out), 0) << out;
  EXPECT_NE(out.find("vk-cpu rel"), std::string::npos) << out;
  EXPECT_NE(out.find("outputs against the CPU backend: 0 of 3 cases differ by more than 1e-04"),
            std::string::npos)
      << out;
  EXPECT_EQ(out.find("MISMATCH"), std::string::npos) << out;
}

// Options that select nothing are refused by name: `--only frob`, a --filter that is in no
// op's name and `--backends gpu` each ran no case, printed an empty table and exited 0.
TEST_F(Cli, BenchRefusesOptionsThatSelectNothing) {
  const std::string img =
      std::string(SCALEHP_SOURCE_DIR) + "/models/samples/two_hands.jpg --K 600,600,255.5,204.5";
  const std::string backends =
      "--backends must list some of cpu, vulkan and torch, each once (comma-separated), got '";
  const std::pair<std::string, std::string> cases[] = {
      {"bench ops --only frob", "scalehp bench: --only must be ops, gemm or overhead, got 'frob'"},
      {"bench ops --filter lineer",
       "scalehp bench: --filter 'lineer' is in no op's name (scalehp op --list names them)"},
      // --only gemm timed linear under any filter; a second --filter replaced the first
      {"bench ops --filter gelu --only gemm",
       "scalehp bench: --only gemm times linear, which --filter 'gelu' does not select"},
      {"bench ops --only overhead --filter relu",
       "scalehp bench: --only overhead times dispatches of no op, so --filter selects nothing there"},
      {"bench ops --filter gelu --filter relu", "scalehp bench: --filter is given twice"},
      {"bench --image " + img + " --backends gpu", "scalehp bench: " + backends + "gpu'"},
      {"bench --image " + img + " --backends cpu,gpu", "scalehp bench: " + backends + "cpu,gpu'"},
      {"bench --image " + img + " --backends cpu,", "scalehp bench: " + backends + "cpu,'"},
      {"bench --image " + img + " --backends cpu,cpu", "scalehp bench: " + backends + "cpu,cpu'"},
      {"bench --image " + img + " --backends cpux", "scalehp bench: " + backends + "cpux'"},
      // a median of at least 3 runs: --reps 1 was taken as 3, unsaid
      {"bench ops --reps 1", "scalehp bench: --reps needs a whole number >= 3, got '1'"},
      {"bench ops --reps 100000000000",
       "scalehp bench: --reps needs a whole number <= 100000, got '100000000000'"},
      // past the grammar's 10^15 too: the option's own bound, not the grammar's
      {"bench ops --reps 99999999999999999999",
       "scalehp bench: --reps needs a whole number <= 100000, got '99999999999999999999'"},
      // past an int: "a median of -1294967296 runs", then map::at
      {"bench --image " + img + " --backends cpu --reps 3000000000",
       "scalehp bench: --reps needs a whole number <= 100000, got '3000000000'"},
      {"bench --image " + img + " --backends cpu --profile 3000000000",
       "scalehp bench: --profile needs a whole number <= 100000, got '3000000000'"},
      // the pipeline's options before --image (was "unknown benchmark '--reps'"), and an option
      // it lacks pointed to the help of `bench ops`, which has it
      {"bench --reps 3000000000 --backends cpu --image " + img,
       "scalehp bench: --reps needs a whole number <= 100000, got '3000000000'"},
      {"bench --image " + img + " --device 0",
       "scalehp bench: unknown option '--device' (see scalehp bench --image --help)"},
  };
  for (const auto& [args, want] : cases) {
    std::string out;
    EXPECT_EQ(run(args, &out), 2) << args << "\n" << out;
    EXPECT_EQ(out, want + "\n") << args;
  }
  std::string out;
  // The PyTorch reference reads the model file again, which standard input cannot give twice.
  EXPECT_EQ(run("bench --image " + img + " --model - --backends cpu,torch < /dev/null", &out), 2);
  EXPECT_EQ(out,
            "scalehp bench: --model -: the PyTorch reference reads the model again, which a pipe cannot give "
            "twice: name its file, or leave torch out of --backends\n");
  // a filter that is part of a name still selects
  ASSERT_EQ(run("bench ops --filter groupn --only ops --reps 3", &out), 0) << out;
  EXPECT_NE(out.find("0 of 3 cases"), std::string::npos) << out;
}

// The command list names every command and the form each is mostly run in
// (eval's and bench's model forms were missing from it).
TEST_F(Cli, HelpListsEveryCommandAndItsMainForm) {
  std::string out;
  ASSERT_EQ(run("--help", &out), 0);
  for (const char* s :
       {"\n  infer IMAGE", "\n  eval --data DIR [--model FILE]", "--gt-xyz GT --pred-xyz PRED",
        "\n  bench ops", "bench --image IMG", "\n  parity --image IMG", "parity --golden DIR",
        "\n  devices\n", "scalehp --version", "\n  solve FILE.json", "\n  op NAME"})
    EXPECT_NE(out.find(s), std::string::npos) << s << "\n" << out;
}

// --help anywhere after a command prints that command's help and exits 0, as
// users append it to a command line they are writing (it was "unknown option",
// and `bench --image --help`, which bench's own help suggests, tried to open an
// image named --help).
TEST_F(Cli, HelpAfterOtherArgumentsShowsTheCommandsHelp) {
  const std::pair<const char*, const char*> cases[] = {
      {"infer a.jpg --K 1,1,1,1 --help", "usage: scalehp infer IMAGE"},
      {"eval --data DIR -h", "usage: scalehp eval --gt-xyz"},
      {"parity --image a.jpg --help", "usage: scalehp parity --image IMG"},
      {"solve a.json --help", "usage: scalehp solve FILE.json"},
      {"devices --help", "usage: scalehp devices"},
      {"op linear --backend cpu --help", "linear: "},
      {"bench ops --reps 3 --help", "usage: scalehp bench ops"},
      {"bench --image --help", "usage: scalehp bench --image IMG"},
      {"bench --image a.jpg --reps 2 -h", "usage: scalehp bench --image IMG"},
      {"bench --reps 2 --image a.jpg -h", "usage: scalehp bench --image IMG"},
  };
  for (const auto& [args, usage] : cases) {
    std::string out;
    EXPECT_EQ(run(args, &out), 0) << args << "\n" << out;
    EXPECT_EQ(out.rfind(usage, 0), 0u) << args << "\n" << out;
  }
}

TEST_F(Cli, OpRunsOnBothBackendsAndMatchesTheReference) {
  std::mt19937 rng(9);
  HostTensor x = scalehp::test::random_tensor({7, 12}, rng), w = scalehp::test::random_tensor({5, 12}, rng);
  scalehp::write_npy(path("x.npy"), x);
  scalehp::write_npy(path("w.npy"), w);
  HostTensor want = scalehp::test::reference("linear", {x, w}, {{"act", "gelu"}})[0];
  for (const char* backend : {"cpu", "vulkan"}) {
    std::string out;
    ASSERT_EQ(run(std::string("op linear --backend ") + backend + " --in x=" + path("x.npy") +
                      " --in w=" + path("w.npy") + " --attr act=gelu --out " + path("y.npy"),
                  &out),
              0)
        << out;
    HostTensor y = scalehp::read_npy(path("y.npy"));
    EXPECT_EQ(y.shape, want.shape);
    EXPECT_LE(scalehp::test::max_rel_error(y, want), 1e-5) << backend;
  }
}

TEST_F(Cli, BadInputsExitWithCode2AndNameTheInput) {
  std::mt19937 rng(10);
  scalehp::write_npy(path("x.npy"), scalehp::test::random_tensor({7, 12}, rng));
  scalehp::write_npy(path("w.npy"), scalehp::test::random_tensor({5, 12}, rng));
  std::ofstream(path("bad.npy")) << "garbage";
  std::string out;
  EXPECT_EQ(
      run("op linear --in x=" + path("bad.npy") + " --in w=" + path("w.npy") + " --out " + path("o.npy"), &out),
      2);
  EXPECT_NE(out.find("input x"), std::string::npos) << out;
  EXPECT_EQ(
      run("op linear --in x=" + path("x.npy") + " --in w=" + path("x.npy") + " --out " + path("o.npy"), &out), 0)
      << "x[7,12] as w[7,12] is a valid shape";
  HostTensor w3({5, 3});
  w3.fill(1.f);
  scalehp::write_npy(path("w3.npy"), w3);
  EXPECT_EQ(
      run("op linear --in x=" + path("x.npy") + " --in w=" + path("w3.npy") + " --out " + path("o.npy"), &out),
      2);
  EXPECT_NE(out.find("input w has shape [5,3]"), std::string::npos) << out;
  HostTensor xi({7, 12}, scalehp::DType::I32);
  scalehp::write_npy(path("xi.npy"), xi);
  EXPECT_EQ(
      run("op linear --in x=" + path("xi.npy") + " --in w=" + path("w.npy") + " --out " + path("o.npy"), &out),
      2);
  EXPECT_NE(out.find("input x is int32"), std::string::npos) << out;
  EXPECT_EQ(run("op linear --in x=" + path("x.npy") + " --out " + path("o.npy"), &out), 2);
  EXPECT_NE(out.find("input w"), std::string::npos) << out;
  EXPECT_EQ(run("op no_such_op", &out), 2);
  EXPECT_EQ(run("op linear --in q=" + path("x.npy") + " --out " + path("o.npy"), &out), 2);
  // The op's own words, without the name the command gives its one graph node ("node out: ")
  EXPECT_EQ(run("op linear --in x=" + path("x.npy") + " --in w=" + path("w.npy") + " --attr act=frob --out " +
                    path("o.npy"),
                &out),
            2);
  EXPECT_EQ(out, "scalehp op: linear: act=frob is not one of none|relu|gelu\n");
  scalehp::write_npy(path("s.npy"), scalehp::HostTensor(scalehp::Shape{}));
  EXPECT_EQ(
      run("op linear --in x=" + path("s.npy") + " --in w=" + path("w.npy") + " --out " + path("o.npy"), &out),
      2);
  EXPECT_EQ(out.rfind("scalehp op: linear: input x has shape [], expected [M,K]", 0), 0u) << out;
}

// Integer attributes past an int were cast to one: conv2d pad=4294967296 ran as pad 0 with
// exit 0, and pad=2000000000 (which fits) was said as a padded input of -294967287 rows. A
// 0-d tensor crashed the CPU backend, whose poison wrote through a null pointer.
TEST_F(Cli, OpRefusesAttributesPastAnIntAndRunsAScalar) {
  std::mt19937 rng(12);
  scalehp::write_npy(path("x.npy"), scalehp::test::random_tensor({3, 9, 9}, rng));
  scalehp::write_npy(path("w.npy"), scalehp::test::random_tensor({4, 3, 3, 3}, rng));
  scalehp::write_npy(path("b.npy"), scalehp::test::random_tensor({4}, rng));
  const std::string conv = "op conv2d --backend cpu --in x=" + path("x.npy") + " --in w=" + path("w.npy") +
                           " --in b=" + path("b.npy");
  for (const auto& [attr, said] : std::vector<std::pair<std::string, std::string>>{
           {"pad=4294967296",
            "scalehp op: attribute pad=4294967296 is out of range (an integer attribute is at most "
            "2147483647 in magnitude)\n"},
           {"stride=-4294967295",
            "scalehp op: attribute stride=-4294967295 is out of range (an integer attribute is at "
            "most 2147483647 in magnitude)\n"},
           {"pad=2000000000",
            "scalehp op: conv2d: the output 4x4000000007x4000000007 has more than 2^31 elements\n"},
       }) {
    std::string out;
    EXPECT_EQ(run(conv + " --attr " + attr + " --out " + path("o.npy"), &out), 2) << attr;
    EXPECT_EQ(out, said) << attr;
  }
  EXPECT_FALSE(std::filesystem::exists(path("o.npy")));

  HostTensor scalar(scalehp::Shape{});
  scalar.f32()[0] = -1.5f;
  scalehp::write_npy(path("s.npy"), scalar);
  for (const char* backend : {"cpu", "vulkan"}) {
    std::string out;
    ASSERT_EQ(run(std::string("op exp --backend ") + backend + " --in x=" + path("s.npy") + " --out " +
                      path("e.npy"),
                  &out),
              0)
        << backend << ": " << out;
    const HostTensor e = scalehp::read_npy(path("e.npy"));
    EXPECT_EQ(e.shape, scalehp::Shape{}) << backend;
    EXPECT_NEAR(e.f32()[0], std::exp(-1.5f), 1e-6) << backend;
  }
}

// pos_sine2d and pos_sine_boxes with temperature=0 gave NaN on both backends with exit 0; an
// attribute that underflows a double was "not a number"; --out y= said "cannot write :", and
// --out - made a file named "-".
TEST_F(Cli, OpRefusesValuesThatGaveNaNOrNoFile) {
  std::mt19937 rng(15);
  scalehp::write_npy(path("map.npy"), scalehp::test::random_tensor({4, 3, 5}, rng));
  scalehp::write_npy(path("boxes.npy"), scalehp::test::random_tensor({6, 4}, rng, 0.f, 1.f));
  scalehp::write_npy(path("x.npy"), scalehp::test::random_tensor({3, 8}, rng));
  const std::string o = " --out " + path("o.npy");
  for (const auto& [args, said] : std::vector<std::pair<std::string, std::string>>{
           {"op pos_sine2d --in x=" + path("map.npy") + " --attr feats=8 --attr temperature=0" + o,
            "pos_sine2d: temperature must be a positive number, got 0"},
           {"op pos_sine_boxes --backend cpu --in boxes=" + path("boxes.npy") +
                " --attr feats=8 --attr temperature=-3" + o,
            "pos_sine_boxes: temperature must be a positive number, got -3"},
           {"op pos_sine2d --in x=" + path("map.npy") + " --attr feats=8 --attr temperature=inf" + o,
            "pos_sine2d: temperature must be a positive number, got inf"},
           {"op inverse_sigmoid --in x=" + path("x.npy") + " --attr eps=1e-400" + o,
            "attribute eps=1e-400 is out of the range of a double"},
           {"op relu --in x=" + path("x.npy") + " --out y=", "--out y= names no file"},
           {"op relu --in x=" + path("x.npy") + " --out -",
            "--out -: op writes .npy files, not standard output"},
       }) {
    std::string out;
    EXPECT_EQ(run(args, &out), 2) << args;
    EXPECT_EQ(out, "scalehp op: " + said + "\n") << args;
  }
  EXPECT_FALSE(std::filesystem::exists(path("o.npy")));
  EXPECT_FALSE(std::filesystem::exists("-"));
  // A folder that is not there: exit 2 before the op runs (it was exit 1 after it).
  std::ofstream(path("file")) << "x";
  for (const auto& [folder, said] : std::vector<std::pair<std::string, std::string>>{
           {path("none"), path("none") + ": no such directory"},
           {path("file"), path("file") + " is not a directory"}}) {
    std::string out;
    EXPECT_EQ(run("op relu --in x=" + path("x.npy") + " --out " + folder + "/y.npy", &out), 2) << folder;
    EXPECT_EQ(out, "scalehp op: --out " + folder + "/y.npy: " + said + "\n") << folder;
  }
}

// On the Vulkan backend, indices past x's rows gave rows of NaN and level shapes that do not
// cover value gave zeros, with exit 0, where the CPU backend refused them; an eps of NaN, 0 or
// below, or one that is 0 as a float32, gave NaN or inf on both, as did a scale or a
// temperature beyond a float32. Each is refused now, on both backends, in the same words.
// An int64 file given for a float32 input was said to be int32 (read_npy reads int64 as int32).
TEST_F(Cli, OpNamesAnInputsDtypeAsItsFileHoldsIt) {
  for (const auto& [descr, said] :
       std::vector<std::pair<std::string, std::string>>{{"<i8", "int64"}, {"<i4", "int32"}}) {
    write_npy_header(path("i.npy"), "{'descr': '" + descr + "', 'fortran_order': False, 'shape': (3,), }");
    std::ofstream(path("i.npy"), std::ios::app).write(std::string(24, '\0').data(), descr == "<i8" ? 24 : 12);
    std::string out;
    EXPECT_EQ(run("op relu --backend cpu --in x=" + path("i.npy") + " --out " + path("o.npy"), &out), 2);
    EXPECT_EQ(out, "scalehp op: relu: input x is " + said + ", expected float32\n");
  }
}

TEST_F(Cli, OpRefusesValuesTheKernelsWouldReadOutOfRangeOnBothBackends) {
  std::mt19937 rng(16);
  // " --in KEY=FILE" for a new file of random floats in [lo, hi], or of given int32 values
  auto npy = [&](const std::string& key, const std::string& file, const scalehp::Shape& shape,
                 float lo = -1.f, float hi = 1.f) {
    scalehp::write_npy(path(file), scalehp::test::random_tensor(shape, rng, lo, hi));
    return " --in " + key + "=" + path(file);
  };
  auto ints = [&](const std::string& key, const scalehp::Shape& shape, const std::vector<int32_t>& v) {
    scalehp::HostTensor t(shape, scalehp::DType::I32);
    std::copy(v.begin(), v.end(), t.i32());
    scalehp::write_npy(path(key + ".npy"), t);
    return " --in " + key + "=" + path(key + ".npy");
  };
  const std::string gather = npy("x", "x.npy", {3, 4}) + ints("idx", {3}, {0, 5, 1});
  const std::string deform = npy("value", "value.npy", {20, 2, 4}) + ints("shapes", {1, 2}, {40, 50}) +
                             npy("loc", "loc.npy", {3, 2, 1, 2, 2}, 0.f, 1.f) +
                             npy("weights", "weights.npy", {3, 2, 1, 2});
  const std::string map = npy("x", "map.npy", {4, 3, 5});
  const std::string norm = map + npy("gamma", "gamma.npy", {4}) + npy("beta", "beta.npy", {4});
  const std::string x8 = npy("x", "x8.npy", {3, 8});
  const std::string rows = x8 + npy("gamma", "g8.npy", {8}) + npy("beta", "b8.npy", {8});
  const std::string boxes = npy("delta", "delta.npy", {5, 4}) + npy("ref", "ref.npy", {5, 4}, 0.f, 1.f);
  const std::string fold = x8 + npy("w", "w.npy", {8, 5});
  const std::string o = " --out " + path("o.npy");
  for (const char* backend : {"vulkan", "cpu"}) {
    const std::string b = std::string(" --backend ") + backend;
    for (const auto& [args, said] : std::vector<std::pair<std::string, std::string>>{
             {"op gather_rows" + b + gather + o, "gather_rows: index 5 is outside [0, 3)"},
             {"op msdeform_attn" + b + deform + o,
              "msdeform_attn: the level shapes cover 2000 tokens but value has S=20"},
             {"op groupnorm" + b + norm + " --attr groups=2 --attr eps=nan" + o,
              "attribute eps=nan is not a finite number"},
             {"op groupnorm" + b + norm + " --attr groups=2 --attr eps=-1" + o,
              "groupnorm: eps must be positive, got -1"},
             {"op groupnorm" + b + norm + " --attr groups=2 --attr eps=inf" + o,
              "attribute eps=inf is not a finite number"},
             {"op layernorm" + b + rows + " --attr eps=1e-50" + o,
              "layernorm: eps must be positive as a float32, got 1e-50"},
             {"op inverse_sigmoid" + b + x8 + " --attr eps=0" + o,
              "inverse_sigmoid: eps must be positive, got 0"},
             {"op box_refine" + b + boxes + " --attr eps=-0.5" + o,
              "box_refine: eps must be positive, got -0.5"},
             {"op head_fold" + b + fold + " --attr scale=1e300" + o,
              "attribute scale=1e300 is beyond the range of a float32 (the kernels' type)"},
             {"op pos_sine2d" + b + map + " --attr feats=8 --attr temperature=1e300" + o,
              "attribute temperature=1e300 is beyond the range of a float32 (the kernels' type)"},
         }) {
      std::string out;
      EXPECT_EQ(run(args, &out), 2) << args;
      EXPECT_EQ(out, "scalehp op: " + said + "\n") << args;
    }
  }
  EXPECT_FALSE(std::filesystem::exists(path("o.npy")));
}

// `--model --json` took "--json" as the model file ("--json: cannot open the model file"), and
// `eval --gt-xyz --pred-xyz P` took "--pred-xyz". An op's stray argument printed its whole
// usage on one line, each newline as \x0a; eval without a form named only one of its two.
TEST_F(Cli, AnOptionWhereAValueBelongsIsRefusedByName) {
  for (const auto& [args, said] : std::vector<std::pair<std::string, std::string>>{
           {"eval --data x --model --json", "scalehp eval: --model needs a value, got the option --json\n"},
           {"eval --gt-xyz --pred-xyz p.json",
            "scalehp eval: --gt-xyz needs a value, got the option --pred-xyz\n"},
           {"infer x.png --K --json", "scalehp infer: --K needs a value, got the option --json\n"},
           {"op relu --in --out o.npy", "scalehp op: --in needs a value, got the option --out\n"},
           {"op relu --in x=x.npy --out o.npy extra",
            "scalehp op: unexpected argument 'extra' (see scalehp op --help)\n"},
           {"eval",
            "scalehp eval: needs --data DIR, or --gt-xyz GT.json and --pred-xyz PRED.json (see scalehp eval "
            "--help)\n"},
       }) {
    std::string out;
    EXPECT_EQ(run(args, &out), 2) << args;
    EXPECT_EQ(out, said) << args;
  }
}

// `--K=500,500,320,240` was refused as an unknown option, where ref.py (argparse) takes it:
// every command now reads an option's value after '=' as well as in the next word.
TEST_F(Cli, AnOptionsValueMayFollowAnEqualsSign) {
  std::mt19937 rng(15);
  HostTensor x = scalehp::test::random_tensor({3, 8}, rng), w = scalehp::test::random_tensor({5, 8}, rng);
  scalehp::write_npy(path("x.npy"), x);
  scalehp::write_npy(path("w.npy"), w);
  const HostTensor want = scalehp::test::reference("linear", {x, w}, {{"act", "relu"}})[0];
  std::string out;
  ASSERT_EQ(run("op linear --backend=cpu --in=x=" + path("x.npy") + " --in w=" + path("w.npy") +
                    " --attr=act=relu --out=" + path("y.npy"),
                &out),
            0)
      << out;
  const HostTensor y = scalehp::read_npy(path("y.npy"));
  EXPECT_EQ(y.shape, want.shape);
  EXPECT_EQ(scalehp::test::max_rel_error(y, want), 0.0);
  for (const auto& [args, said] : std::vector<std::pair<std::string, std::string>>{
           {"infer x.png --K=1,1,1,1 --json=1", "scalehp infer: --json takes no value, got '--json=1'\n"},
           {"infer x.png --K=", "scalehp infer: --K needs a value, got an empty one\n"},
           {"eval --data=x --model=--json", "scalehp eval: --model needs a value, got the option --json\n"},
           {"infer x.png --K=1,1,1,1 --weird=1",
            "scalehp infer: unknown option '--weird' (see scalehp infer --help)\n"},
           {"bench ops --filter=relu --filter=gelu", "scalehp bench: --filter is given twice\n"},
       }) {
    EXPECT_EQ(run(args, &out), 2) << args;
    EXPECT_EQ(out, said) << args;
  }
}

// --device with --backend cpu was taken without a word, as if a device had been chosen.
TEST_F(Cli, ADeviceForTheCpuBackendIsRefused) {
  const std::string sample = std::string(SCALEHP_SOURCE_DIR) + "/models/samples/one_hand.jpg";
  std::mt19937 rng(14);
  scalehp::write_npy(path("x.npy"), scalehp::test::random_tensor({2, 4}, rng));
  const std::string said = "--device picks a Vulkan device, and --backend cpu runs on none\n";
  for (const auto& [args, command] : std::vector<std::pair<std::string, std::string>>{
           {"infer " + sample + " --K 500,500,255.5,191.5 --backend cpu --device 0", "infer"},
           {"op relu --backend cpu --device 0 --in x=" + path("x.npy") + " --out " + path("o.npy"), "op"},
       }) {
    std::string out;
    EXPECT_EQ(run(args, &out), 2) << args;
    EXPECT_EQ(out, "scalehp " + command + ": " + said) << args;
  }
  EXPECT_FALSE(std::filesystem::exists(path("o.npy")));
}

// A directory at the pipeline cache's path failed every Vulkan command ("basic_filebuf::
// underflow error reading the file: Is a directory"), and a FIFO there hung it: a cache that
// cannot be read only costs compile time.
TEST_F(Cli, APipelineCacheThatIsNotAFileIsPassedOver) {
  std::mt19937 rng(13);
  scalehp::write_npy(path("x.npy"), scalehp::test::random_tensor({2, 4}, rng));
  const std::string op = "op relu --in x=" + path("x.npy") + " --out " + path("o.npy");
  const std::string env = "XDG_CACHE_HOME='" + path("cache") + "'";
  ASSERT_EQ(CliTest::run(op, env).rc, 0);
  std::string cache;
  for (const auto& e : std::filesystem::directory_iterator(path("cache") + "/scalehp"))
    if (e.path().filename().string().rfind("pipelines-", 0) == 0) cache = e.path().string();
  ASSERT_FALSE(cache.empty()) << "no pipelines-*.bin written";
  std::filesystem::remove(cache);
  std::filesystem::create_directory(cache);
  scalehp::test::CliRun r = CliTest::run(op, env);
  EXPECT_EQ(r.rc, 0) << r.err;
  EXPECT_EQ(r.err, "");
  std::filesystem::remove(cache);
  ASSERT_EQ(mkfifo(cache.c_str(), 0600), 0);
  r = CliTest::run(op, "timeout 60 env " + env);
  EXPECT_EQ(r.rc, 0) << "124: the FIFO blocked the start; " << r.err;
  EXPECT_EQ(r.err, "");
}

// An option's empty value read as the option left out (`--model ""` the bundled model, `--out ""`
// no output, `eval --data ""` "needs --data"), and an empty argument as a file named "": every
// command refuses both by name, before anything is run.
TEST_F(Cli, AnEmptyValueOrArgumentIsRefusedByEveryCommand) {
  for (const auto& [args, said] : std::vector<std::pair<std::string, std::string>>{
           {"infer x.png --K 1,1,1,1 --out ''", "scalehp infer: --out needs a value, got an empty one\n"},
           {"infer '' --K 1,1,1,1",
            "scalehp infer: an empty argument where a file was expected (see scalehp "
            "infer --help)\n"},
           {"eval --data x --model ''", "scalehp eval: --model needs a value, got an empty one\n"},
           {"eval --gt-xyz '' --pred-xyz p.json", "scalehp eval: --gt-xyz needs a value, got an empty one\n"},
           {"parity --image x.png --model ''", "scalehp parity: --model needs a value, got an empty one\n"},
           {"bench ops --filter ''", "scalehp bench: --filter needs a value, got an empty one\n"},
           {"op linear --out ''", "scalehp op: --out needs a value, got an empty one\n"},
           {"solve ''",
            "scalehp solve: an empty argument where FILE.json was expected (see scalehp solve "
            "--help)\n"},
       }) {
    std::string out;
    EXPECT_EQ(run(args, &out), 2) << args;
    EXPECT_EQ(out, said) << args;
  }
}

// An input, attribute or output given twice is refused: the later one was taken (and
// `--out o.npy --out p.npy` wrote only p.npy). A one-output op takes --out NAME=FILE as a
// several-output op does: it wrote a file named "y=o.npy".
TEST_F(Cli, OpRefusesAKeyGivenTwiceAndTakesTheOutputsName) {
  std::mt19937 rng(11);
  scalehp::write_npy(path("x.npy"), scalehp::test::random_tensor({7, 12}, rng));
  scalehp::write_npy(path("w.npy"), scalehp::test::random_tensor({5, 12}, rng));
  const std::string op = "op linear --backend cpu --in x=" + path("x.npy") + " --in w=" + path("w.npy");
  const std::pair<std::string, std::string> cases[] = {
      {op + " --in x=" + path("w.npy") + " --out " + path("o.npy"), "scalehp op: --in x is given twice\n"},
      {op + " --attr act=relu --attr act=gelu --out " + path("o.npy"),
       "scalehp op: --attr act is given twice\n"},
      {op + " --out " + path("o.npy") + " --out " + path("p.npy"),
       "scalehp op: --out y is given twice (linear has one output)\n"},
      {op + " --out y=" + path("o.npy") + " --out " + path("p.npy"),
       "scalehp op: --out y is given twice (linear has one output)\n"},
  };
  for (const auto& [args, want] : cases) {
    std::string out;
    EXPECT_EQ(run(args, &out), 2) << args;
    EXPECT_EQ(out, want) << args;
  }
  EXPECT_FALSE(std::filesystem::exists(path("o.npy")));
  EXPECT_FALSE(std::filesystem::exists(path("p.npy")));
  std::string out;
  ASSERT_EQ(run(op + " --out y=" + path("named.npy"), &out), 0) << out;
  EXPECT_EQ(scalehp::read_npy(path("named.npy")).shape, (scalehp::Shape{7, 5}));
  ASSERT_EQ(run(op + " --out " + path("a=b.npy"), &out), 0) << out;  // a file whose name holds '='
  EXPECT_EQ(scalehp::read_npy(path("a=b.npy")).shape, (scalehp::Shape{7, 5}));
}

// The environment's switches are checked by every command: SCALEHP_VALIDATION=yes was refused
// only where a Vulkan context was made, and `devices`, `solve` or infer on the CPU backend ran
// without the validation that was asked for.
TEST_F(Cli, EveryCommandRefusesASwitchOfTheEnvironmentThatIsNeitherOnNorOff) {
  const std::string img = std::string(SCALEHP_SOURCE_DIR) + "/models/samples/two_hands.jpg";
  for (const std::string& args :
       {std::string("devices"), std::string("solve none.json"),
        "infer " + img + " --K 600,600,255.5,204.5 --backend cpu", std::string("op --list")}) {
    for (const auto& [env, said] : std::vector<std::pair<std::string, std::string>>{
             {"SCALEHP_VALIDATION=yes", "SCALEHP_VALIDATION='yes' must be 1 (on) or 0 (off)"},
             {"SCALEHP_FORCE_STAGING=true", "SCALEHP_FORCE_STAGING='true' must be 1 (on) or 0 (off)"},
             {"SCALEHP_MIN_ALIGNMENT=48",
              "SCALEHP_MIN_ALIGNMENT='48' is not a power of two from 16 to 65536 (bytes)"},
         }) {
      const scalehp::test::CliRun r = CliTest::run(args, env);
      EXPECT_EQ(r.rc, 2) << env << " " << args;
      const std::string command = args.substr(0, args.find(' '));
      EXPECT_EQ(r.err, "scalehp " + command + ": " + said + "\n") << env << " " << args;
      EXPECT_EQ(r.out, "") << env << " " << args;
    }
  }
}

// `devices` is where a user looks for the SCALEHP_DEVICE to give: with one that picks no
// device, it refused with "see `scalehp devices`", the command that refused. It lists the
// devices, none marked, and then says what is wrong (exit 2).
TEST_F(Cli, DevicesListsThemWhenScalehpDeviceNamesNone) {
  const scalehp::test::CliRun all = CliTest::run("devices");
  ASSERT_EQ(all.rc, 0) << all.err;
  for (const auto& [env, why] : std::vector<std::pair<std::string, std::string>>{
           {"SCALEHP_DEVICE=99", "device 99 does not exist ("},
           {"SCALEHP_DEVICE=nosuchgpu", "no Vulkan device's name contains 'nosuchgpu'"}}) {
    const scalehp::test::CliRun r = CliTest::run("devices", env);
    EXPECT_EQ(r.rc, 2) << env;
    std::string unmarked = all.out;
    for (size_t at = 0; (at = unmarked.find("\n*", at)) != std::string::npos;) unmarked[++at] = ' ';
    if (!unmarked.empty() && unmarked[0] == '*') unmarked[0] = ' ';
    EXPECT_EQ(r.out, unmarked) << env;
    const std::string head =
        "scalehp devices: " + env.substr(0, env.find('=')) + "='" + env.substr(env.find('=') + 1) +
        "' picks none of these devices, so every command that runs on Vulkan refuses it: " + why;
    EXPECT_EQ(r.err.rfind(head, 0), 0u) << r.err;
    EXPECT_EQ(r.err.find("see `scalehp devices`"), std::string::npos) << r.err;
  }
}

TEST_F(Cli, DevicesListsTheLimits) {
  std::string out;
  ASSERT_EQ(run("devices", &out), 0) << out;
  for (const char* s : {"subgroup size", "shared memory", "max storage buffer range", "driver", "Vulkan API",
                        "subgroup ops (compute)    basic, vote, arithmetic"})
    EXPECT_NE(out.find(s), std::string::npos) << s;
  int devices = 0, defaults = 0;  // lines " N: name", and "*N: name" for the device the engine takes
  std::istringstream lines(out);
  for (std::string line; std::getline(lines, line);)
    if (line.size() > 1 && (line[0] == ' ' || line[0] == '*') && std::isdigit((unsigned char)line[1])) {
      ++devices;
      defaults += line[0] == '*';
    }
  EXPECT_EQ(defaults, 1) << out;
  if (devices == 1 && out.find("llvmpipe") != std::string::npos) {  // lavapipe has all the shaders use
    EXPECT_EQ(out.find("cannot run the engine"), std::string::npos) << out;
  }
}

// Standard output to a file or a pipe is buffered, so a write that fails (a full disk) shows
// only when the buffer is flushed: the run must then fail and say why, not exit 0 with its
// output cut short. /dev/full fails every write with ENOSPC; `--version` is one short line,
// `op --list` is longer than stdio's default buffer of 4 KiB.
TEST_F(Cli, OutputThatCannotBeWrittenFailsTheRun) {
  if (!std::filesystem::exists("/dev/full")) GTEST_SKIP() << "no /dev/full";
  for (const char* args : {"--version", "op --list", "help"}) {
    const std::string err = path("stderr");
    const std::string cmd = "'" + std::string(SCALEHP_CLI) + "' " + args + " > /dev/full 2> " + err;
    const int status = std::system(cmd.c_str());
    ASSERT_TRUE(WIFEXITED(status)) << args;
    EXPECT_EQ(WEXITSTATUS(status), 1) << args;
    EXPECT_NE(
        scalehp::test::slurp(err).find("error: could not write standard output: No space left on device\n"),
        std::string::npos)
        << args << ": " << scalehp::test::slurp(err);
    std::string out;
    EXPECT_EQ(run(args, &out), 0) << args << ": " << out;  // the same run to a file succeeds
  }
}
