// The model-file reader against well-formed and damaged files built in memory.
#include "model_file.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <fstream>
#include <nlohmann/json.hpp>
#include <random>

#include "error.h"

namespace {

using scalehp::InputError;
using scalehp::ModelFile;

struct Entry {
  std::string name, dtype;
  std::vector<int64_t> shape;
  std::vector<uint8_t> bytes;
};

std::vector<uint8_t> floats_bytes(const std::vector<float>& v) {
  std::vector<uint8_t> b(v.size() * 4);
  std::memcpy(b.data(), v.data(), b.size());
  return b;
}

// Writes entries back to back in the safetensors layout.
std::vector<uint8_t> build(const std::vector<Entry>& entries, nlohmann::json metadata = {{"scalehp.format", "1"}}) {
  nlohmann::json header;
  header["__metadata__"] = metadata;
  size_t off = 0;
  for (const Entry& e : entries) {
    header[e.name] = {{"dtype", e.dtype}, {"shape", e.shape}, {"data_offsets", {off, off + e.bytes.size()}}};
    off += e.bytes.size();
  }
  const std::string h = header.dump();
  std::vector<uint8_t> out(8 + h.size());
  for (int i = 0; i < 8; ++i) out[size_t(i)] = uint8_t((uint64_t(h.size()) >> (8 * i)) & 0xff);
  std::memcpy(out.data() + 8, h.data(), h.size());
  for (const Entry& e : entries) out.insert(out.end(), e.bytes.begin(), e.bytes.end());
  return out;
}

std::string error_of(const std::vector<uint8_t>& bytes, const std::string& name = "",
                     std::vector<int64_t> shape = {}) {
  try {
    ModelFile m = ModelFile::parse(bytes, "m.safetensors");
    if (!name.empty()) m.floats(name, shape);
  } catch (const InputError& e) {
    return e.what();
  }
  return "";
}

std::vector<float> random_floats(size_t n, unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-2.f, 2.f);
  std::vector<float> v(n);
  for (float& x : v) x = u(rng);
  return v;
}

TEST(ModelFile, ReadsF32F16AndIntsWithMetadata) {
  const auto w = random_floats(6 * 5, 1);
  // 1.0, -2.0, 0.5, 65504 (largest half), 2^-24 (smallest subnormal) as IEEE halves.
  const uint16_t halves[] = {0x3c00, 0xc000, 0x3800, 0x7bff, 0x0001};
  std::vector<uint8_t> hb(sizeof(halves));
  std::memcpy(hb.data(), halves, sizeof(halves));
  std::vector<uint8_t> ib(3 * 8);
  const int64_t ints[] = {101, 2192, -7};
  std::memcpy(ib.data(), ints, sizeof(ints));
  const auto bytes = build({{"a.weight", "F32", {6, 5}, floats_bytes(w)},
                            {"h", "F16", {5}, hb},
                            {"ids", "I64", {3}, ib}},
                           {{"scalehp.format", "1"}, {"scalehp.config", "{\"hidden\": 64}"}});
  ModelFile m = ModelFile::parse(bytes, "m.safetensors");
  EXPECT_EQ(m.metadata("scalehp.format"), "1");
  EXPECT_EQ(m.names().size(), 3u);
  EXPECT_EQ(m.floats("a.weight", {6, 5}), w);
  const auto h = m.floats("h", {5});
  EXPECT_EQ(h[0], 1.0f);
  EXPECT_EQ(h[1], -2.0f);
  EXPECT_EQ(h[2], 0.5f);
  EXPECT_EQ(h[3], 65504.0f);
  EXPECT_EQ(h[4], std::ldexp(1.0f, -24));
  EXPECT_EQ(m.ints("ids", {3}), std::vector<int64_t>({101, 2192, -7}));
}

TEST(ModelFile, NamesTheTensorOnWrongShapeMissingOrNaN) {
  auto w = random_floats(4 * 3, 2);
  const auto good = build({{"transformer.level_embed", "F32", {4, 3}, floats_bytes(w)}});
  EXPECT_EQ(error_of(good, "transformer.level_embed", {3, 4}),
            "m.safetensors: tensor transformer.level_embed has shape [4,3], expected [3,4]");
  EXPECT_EQ(error_of(good, "transformer.tgt_embed", {4}), "m.safetensors: tensor transformer.tgt_embed is missing");
  w[7] = std::nanf("");
  EXPECT_NE(error_of(build({{"x", "F32", {12}, floats_bytes(w)}}), "x", {12}).find("non-finite value at flat index 7"),
            std::string::npos);
  EXPECT_EQ(error_of(good), "");
  EXPECT_THROW(ModelFile::parse(good, "m").metadata("scalehp.config"), InputError);
}

TEST(ModelFile, RefusesEveryKindOfDamage) {
  const auto w = floats_bytes(random_floats(8, 3));
  const auto good = build({{"a", "F32", {2, 4}, w}, {"b", "F32", {8}, w}});
  ASSERT_EQ(error_of(good), "");

  // Empty, shorter than the length field, and every truncation of the file.
  EXPECT_NE(error_of({}).find("shorter than the 8-byte header length"), std::string::npos);
  for (size_t cut = 0; cut < good.size(); cut += 7) {
    std::vector<uint8_t> t(good.begin(), good.begin() + cut);
    EXPECT_NE(error_of(t), "") << "truncated to " << cut << " bytes";
  }
  // A header length that points past the end.
  auto bad_len = good;
  bad_len[5] = 0x7f;
  EXPECT_NE(error_of(bad_len).find("header length"), std::string::npos);
  // A zip archive, as torch.save writes a training checkpoint: named for what it likely is.
  std::vector<uint8_t> zip = {'P', 'K', 3, 4};
  zip.resize(200, 0);
  EXPECT_NE(
      error_of(zip).find("a zip archive (a training checkpoint such as ref.py train's last.pt?), not a model "
                         "file: `ref.py export --checkpoint FILE"),
      std::string::npos)
      << error_of(zip);
  // A header that is not JSON.
  auto not_json = good;
  not_json[8] = '#';
  EXPECT_NE(error_of(not_json).find("not valid JSON"), std::string::npos);
  // A flipped byte inside a tensor name: the parser quotes what it read, and the
  // message shows the byte as \xNN instead of writing invalid UTF-8.
  auto bad_utf8 = good;
  const std::vector<uint8_t> key = {'"', 'a', '"'};
  const auto name_at = std::search(bad_utf8.begin() + 8, bad_utf8.end(), key.begin(), key.end()) - bad_utf8.begin();
  bad_utf8[size_t(name_at) + 1] = 0xfd;
  const std::string utf8_error = error_of(bad_utf8);
  EXPECT_NE(utf8_error.find("not valid JSON"), std::string::npos) << utf8_error;
  EXPECT_NE(utf8_error.find("\\xfd"), std::string::npos) << utf8_error;
  for (const unsigned char c : utf8_error) EXPECT_TRUE(c >= 0x20 && c < 0x7f) << int(c) << " in " << utf8_error;
  // Unknown dtype, size mismatch, overlapping tensors, negative shape.
  EXPECT_NE(error_of(build({{"a", "F64", {2}, w}})).find("dtype F64"), std::string::npos);
  EXPECT_NE(error_of(build({{"a", "F32", {3, 4}, w}})).find("expected 48"), std::string::npos);
  {
    nlohmann::json header = {{"a", {{"dtype", "F32"}, {"shape", {4}}, {"data_offsets", {0, 16}}}},
                             {"b", {{"dtype", "F32"}, {"shape", {4}}, {"data_offsets", {8, 24}}}}};
    const std::string h = header.dump();
    std::vector<uint8_t> bytes(8, 0);
    bytes[0] = uint8_t(h.size());
    bytes.insert(bytes.end(), h.begin(), h.end());
    bytes.insert(bytes.end(), 32, 0);
    EXPECT_NE(error_of(bytes).find("overlap"), std::string::npos);
  }
  {
    nlohmann::json header = {{"a", {{"dtype", "F32"}, {"shape", {-1}}, {"data_offsets", {0, 4}}}}};
    const std::string h = header.dump();
    std::vector<uint8_t> bytes(8, 0);
    bytes[0] = uint8_t(h.size());
    bytes.insert(bytes.end(), h.begin(), h.end());
    bytes.insert(bytes.end(), 4, 0);
    EXPECT_NE(error_of(bytes).find("negative"), std::string::npos);
  }
}

// A header and data section as given, with the header length in front.
std::vector<uint8_t> raw_file(const std::string& header, size_t data_bytes) {
  std::vector<uint8_t> bytes(8 + header.size() + data_bytes, 1);
  for (int i = 0; i < 8; ++i) bytes[size_t(i)] = uint8_t((uint64_t(header.size()) >> (8 * i)) & 0xff);
  std::memcpy(bytes.data() + 8, header.data(), header.size());
  return bytes;
}

// The data section is the tensors end to end. Bytes past the last tensor were taken (a
// 12 GB tail read whole), a gap passed unnoticed, and a zero-size tensor sorted after one at
// the same offset was called an overlap.
TEST(ModelFile, TheDataSectionIsTheTensorsEndToEnd) {
  const auto w = floats_bytes(random_floats(8, 4));
  auto tail = build({{"a", "F32", {2, 4}, w}, {"b", "F32", {8}, w}});
  ASSERT_EQ(error_of(tail), "");
  tail.insert(tail.end(), 5, 0);
  EXPECT_EQ(error_of(tail),
            "m.safetensors: corrupt model file: 5 bytes after the last tensor's data (64 of the 69-byte data "
            "section) belong to no tensor");
  const nlohmann::json gap = {{"a", {{"dtype", "F32"}, {"shape", {4}}, {"data_offsets", {0, 16}}}},
                              {"b", {{"dtype", "F32"}, {"shape", {4}}, {"data_offsets", {20, 36}}}}};
  EXPECT_EQ(
      error_of(raw_file(gap.dump(), 36)),
      "m.safetensors: corrupt model file: bytes 16 to 20 of the data section, before tensor b, belong to no "
      "tensor");
  const nlohmann::json late = {{"a", {{"dtype", "F32"}, {"shape", {4}}, {"data_offsets", {4, 20}}}}};
  EXPECT_NE(error_of(raw_file(late.dump(), 20)).find("bytes 0 to 4 of the data section, before tensor a"),
            std::string::npos);
  // Zero-size tensors at the offset of another, in either name order.
  for (const char* empty : {"0.empty", "z.empty"}) {
    const nlohmann::json h = {{"a", {{"dtype", "F32"}, {"shape", {4}}, {"data_offsets", {0, 16}}}},
                              {empty, {{"dtype", "F32"}, {"shape", {0}}, {"data_offsets", {0, 0}}}}};
    EXPECT_EQ(error_of(raw_file(h.dump(), 16)), "") << empty;
  }
  // A tensor listed twice was read as its last entry, without a word (nlohmann and Python's
  // json keep the last key); so was a metadata key.
  const std::string entry = R"({"dtype": "F32", "shape": [4], "data_offsets": )";
  EXPECT_EQ(error_of(raw_file("{\"a\": " + entry + "[0, 16]}, \"a\": " + entry + "[16, 32]}}", 32)),
            "m.safetensors: corrupt model file: the header's 'a' is given twice in one object");
  EXPECT_EQ(error_of(raw_file(R"({"__metadata__": {"x": "1", "x": "2"}})", 0)),
            "m.safetensors: corrupt model file: the header's 'x' is given twice in one object");
  // NaN, Infinity and -Infinity are named, in ref.py's words (Python's json reads them).
  for (const std::string c : {"NaN", "Infinity", "-Infinity"})
    EXPECT_EQ(error_of(raw_file("{\"__metadata__\": {\"x\": " + c + "}}", 0)),
              "m.safetensors: corrupt model file: the header is not valid JSON (" + c + " is not JSON)");
  // A header padded with NUL bytes: the parser stopped at the first and read the rest as JSON.
  std::string padded =
      nlohmann::json{{"a", {{"dtype", "F32"}, {"shape", {4}}, {"data_offsets", {0, 16}}}}}.dump();
  const size_t nul_at = 8 + padded.size();
  padded.append(6, '\0');
  EXPECT_EQ(error_of(raw_file(padded, 16)),
            "m.safetensors: corrupt model file: the header holds a NUL byte at offset " +
                std::to_string(nul_at) + " (it is JSON, padded with spaces)");
}

// Integers are I64 or I32, a mask BOOL: the reference reads exactly these, and a BOOL read
// as indices or an I64 read as a mask gave one tool a result the other refused.
TEST(ModelFile, IntegerAndMaskTensorsHaveTheirOwnDtypes) {
  std::vector<uint8_t> i32(3 * 4), i64(3 * 8);
  const int32_t a[] = {5, -1, 70000};
  const int64_t b[] = {5, -1, 70000};
  std::memcpy(i32.data(), a, sizeof(a));
  std::memcpy(i64.data(), b, sizeof(b));
  const std::vector<uint8_t> mask = {1, 0, 1};
  const auto bytes = build({{"i32", "I32", {3}, i32},
                            {"i64", "I64", {3}, i64},
                            {"mask", "BOOL", {3}, mask},
                            {"w", "F32", {3}, floats_bytes(random_floats(3, 5))}});
  ModelFile m = ModelFile::parse(bytes, "m.safetensors");
  EXPECT_EQ(m.ints("i32", {3}), std::vector<int64_t>({5, -1, 70000}));
  EXPECT_EQ(m.ints("i64", {3}), std::vector<int64_t>({5, -1, 70000}));
  EXPECT_EQ(m.bools("mask", {3}), std::vector<int64_t>({1, 0, 1}));
  auto message = [&](auto read) {
    try {
      read();
    } catch (const InputError& e) {
      return std::string(e.what());
    }
    return std::string();
  };
  EXPECT_EQ(message([&] { m.ints("mask", {3}); }),
            "m.safetensors: tensor mask has dtype BOOL, expected I64 or I32");
  EXPECT_EQ(message([&] { m.ints("w", {3}); }), "m.safetensors: tensor w has dtype F32, expected I64 or I32");
  EXPECT_EQ(message([&] { m.bools("i64", {3}); }), "m.safetensors: tensor i64 has dtype I64, expected BOOL");
  EXPECT_EQ(message([&] { m.floats("mask", {3}); }),
            "m.safetensors: tensor mask has dtype BOOL, expected a float type");
}

TEST(ModelFile, OpenRefusesADirectory) {
  const std::string dir = ::testing::TempDir();
  try {
    ModelFile::open(dir);
    FAIL() << "expected an InputError";
  } catch (const InputError& e) {
    EXPECT_STREQ(e.what(), (dir + ": is a directory, not a model file").c_str());
  }
}

void write_file(const std::string& path, const std::vector<uint8_t>& bytes) {
  std::ofstream(path, std::ios::binary)
      .write(reinterpret_cast<const char*>(bytes.data()), std::streamsize(bytes.size()));
}

// ModelFile::open maps the file: the same tensors as parsing its bytes, still
// there after the file is deleted and the ModelFile moved, and on disk the same
// errors for an empty or truncated file.
TEST(ModelFile, OpenMapsTheFileAndReadsWhatParseReads) {
  const std::vector<float> w = random_floats(1000, 3);
  const auto bytes =
      build({{"a.weight", "F32", {40, 25}, floats_bytes(w)}, {"b", "F32", {3}, floats_bytes({1, 2, 3})}});
  const std::string path = ::testing::TempDir() + "model_file_test.safetensors";
  write_file(path, bytes);
  ModelFile opened = ModelFile::open(path);
  std::remove(path.c_str());
  const ModelFile moved = std::move(opened);
  EXPECT_EQ(moved.floats("a.weight", {40, 25}), w);
  EXPECT_EQ(moved.floats("b", {3}), (std::vector<float>{1, 2, 3}));
  EXPECT_EQ(moved.metadata("scalehp.format"), "1");
  std::vector<float> into(1000);
  moved.floats_into("a.weight", {40, 25}, into.data());
  EXPECT_EQ(into, w);

  for (size_t keep : {size_t(0), size_t(5), bytes.size() - 1}) {
    const std::vector<uint8_t> cut(bytes.begin(), bytes.begin() + long(keep));
    write_file(path, cut);
    std::string on_disk;
    try {
      ModelFile::open(path);
    } catch (const InputError& e) {
      on_disk = e.what();
    }
    std::remove(path.c_str());
    std::string in_memory;
    try {
      ModelFile::parse(cut, path);
    } catch (const InputError& e) {
      in_memory = e.what();
    }
    EXPECT_FALSE(on_disk.empty()) << keep << " bytes";
    EXPECT_EQ(on_disk, in_memory) << keep << " bytes";
  }
}

TEST(ModelFile, OpenReportsMissingFile) {
  try {
    ModelFile::open("/nonexistent/model.safetensors");
    FAIL() << "expected an InputError";
  } catch (const InputError& e) {
    EXPECT_STREQ(e.what(),
                 "/nonexistent/model.safetensors: cannot open the model file: No such file or directory");
  }
}

}  // namespace
