// Every way a weight file can be bad gets a clear error (and exit code 2 from the CLI), and the
// formats other writers produce load: bare state dicts, keys without "module.", protocol 4.
#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <opencv2/core.hpp>

#include <cstring>
#include <memory>

#include "sm4depth/checkpoint.h"
#include "sm4depth/depth_model.h"
#include "state_dict.h"
#include "test_support.h"
#include "torch_zip_writer.h"

namespace sm4depth {
namespace {

using ::sm4depth::testing::BuildStoredZip;
using ::sm4depth::testing::BuildTorchZip;
using ::sm4depth::testing::FakeTensor;
using ::sm4depth::testing::TorchZipOptions;
using ::sm4depth::testing::WriteFileBytes;
using ::testing::HasSubstr;

using TensorList = std::vector<std::pair<std::string, FakeTensor>>;

const char* StorageName(DType t) {
  switch (t) {
    case DType::kInt64: return "LongStorage";
    case DType::kFloat16: return "HalfStorage";
    default: return "FloatStorage";
  }
}

// The fixture's weights as plain tensors, to rebuild in other layouts.
TensorList FixtureTensors(const std::string& dir) {
  auto dict = ReadStateDict(dir + "/model.safetensors");
  EXPECT_TRUE(dict.ok()) << dict.status();
  TensorList out;
  for (const auto& [name, t] : dict->tensors) {
    FakeTensor f;
    f.storage_type = StorageName(t.dtype);
    f.element_size = DTypeSize(t.dtype);
    f.shape = t.shape;
    f.data.resize(static_cast<size_t>(t.numel()) * f.element_size);
    t.CopyContiguous(reinterpret_cast<uint8_t*>(f.data.data()));
    out.emplace_back(name, std::move(f));
  }
  return out;
}

std::string TempFile(const std::string& name) {
  static const std::string dir = testing::MakeTempDir("loader");
  return dir + "/" + name;
}

absl::Status LoadStatus(const std::string& path) {
  auto model = DepthModel::Load(path, ModelOptions{});
  return model.status();
}

std::string WriteTorchZip(const std::string& name, const TensorList& t,
                          const TorchZipOptions& o = {}) {
  std::string path = TempFile(name);
  WriteFileBytes(path, BuildTorchZip(t, o));
  return path;
}

// A safetensors file from the fixture tensors, written by the project's own writer.
std::string WriteSafetensorsFile(const std::string& name, const TensorList& tensors) {
  std::string path = TempFile(name);
  std::string zip_path = WriteTorchZip(name + ".pth", tensors, TorchZipOptions{});
  auto dict = ReadStateDict(zip_path);
  EXPECT_TRUE(dict.ok()) << dict.status();
  EXPECT_TRUE(WriteSafetensors(*dict, path, {}).ok());
  return path;
}

TEST(TorchZipLoader, LoadsTheAuthorsLayoutWithModulePrefix) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  auto s = InspectCheckpoint(dir + "/checkpoint.pth");
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_EQ(s->format, WeightsFormat::kTorchZip);
  EXPECT_EQ(s->variant, "tiny");
  EXPECT_TRUE(s->stripped_module_prefix);
  EXPECT_EQ(s->global_step, 123456);
  EXPECT_EQ(s->config.range_domains, 4);
  EXPECT_EQ(s->config.bins, 64);
  EXPECT_EQ(s->tensors, 451);
}

TEST(TorchZipLoader, LoadsBareStateDictWithoutModulePrefix) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  TorchZipOptions o;
  o.wrap_in_model = false;
  o.module_prefix = false;
  o.archive_name = "archive";
  std::string path = WriteTorchZip("bare.pth", FixtureTensors(dir), o);
  auto s = InspectCheckpoint(path);
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_FALSE(s->stripped_module_prefix);
  EXPECT_FALSE(s->global_step.has_value());
  EXPECT_TRUE(LoadStatus(path).ok()) << LoadStatus(path);
}

TEST(TorchZipLoader, LoadsProtocolFourOpcodes) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  TorchZipOptions o;
  o.protocol = 4;  // FRAME, MEMOIZE, STACK_GLOBAL, SHORT_BINUNICODE, NEWTRUE
  std::string path = WriteTorchZip("proto4.pth", FixtureTensors(dir), o);
  EXPECT_TRUE(LoadStatus(path).ok()) << LoadStatus(path);
}

TEST(TorchZipLoader, LoadedWeightsEqualTheFixtures) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  TorchZipOptions o;
  o.wrap_in_model = false;
  auto a = DepthModel::Load(WriteTorchZip("same.pth", FixtureTensors(dir), o), ModelOptions{});
  auto b = DepthModel::Load(dir + "/model.safetensors", ModelOptions{});
  ASSERT_TRUE(a.ok() && b.ok());
  cv::Mat grey(kAlignedHeight, kAlignedWidth, CV_32FC3, cv::Scalar(0.2, 0.5, 0.8));
  auto pa = (*a)->Predict({grey});
  auto pb = (*b)->Predict({grey});
  ASSERT_TRUE(pa.ok() && pb.ok());
  EXPECT_EQ(cv::norm((*pa)[0].depth, (*pb)[0].depth, cv::NORM_INF), 0.0);
}

TEST(TorchZipLoader, RefusesGlobalOutsideTheAllowList) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  TorchZipOptions o;
  o.extra_global = "os system";
  absl::Status st = LoadStatus(WriteTorchZip("hostile.pth", FixtureTensors(dir), o));
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("'os.system' is not on the allow-list"));
  EXPECT_THAT(st.message(), HasSubstr("pickle offset"));
}

TEST(TorchZipLoader, RefusesBuiltinsEvalViaStackGlobal) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  TorchZipOptions o;
  o.protocol = 4;
  o.extra_global = "builtins eval";
  absl::Status st = LoadStatus(WriteTorchZip("hostile4.pth", FixtureTensors(dir), o));
  EXPECT_THAT(st.message(), HasSubstr("'builtins.eval' is not on the allow-list"));
}

TEST(TorchZipLoader, RefusesUnknownStorageDtype) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  TensorList t = FixtureTensors(dir);
  t[3].second.storage_type = "ComplexFloatStorage";
  absl::Status st = LoadStatus(WriteTorchZip("complex.pth", t));
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("unsupported tensor dtype: storage type "
                                      "torch.ComplexFloatStorage"));
}

TEST(TorchZipLoader, RefusesUnsupportedOpcodeWithNameAndOffset) {
  std::string pickle = "\x80\x02(i__main__\nEvil\n.";
  std::string path = TempFile("inst.pth");
  WriteFileBytes(path, BuildStoredZip({{"a/data.pkl", pickle}, {"a/version", "3\n"}}));
  absl::Status st = LoadStatus(path);
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("unsupported pickle opcode INST (0x69)"));
  EXPECT_THAT(st.message(), HasSubstr("pickle offset 3"));
}

TEST(TorchZipLoader, RefusesTruncatedFile) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  std::string bytes = testing::ReadFileBytes(dir + "/checkpoint.pth");
  for (double keep : {0.5, 0.999}) {
    std::string path = TempFile("truncated.pth");
    WriteFileBytes(path, bytes.substr(0, static_cast<size_t>(bytes.size() * keep)));
    absl::Status st = LoadStatus(path);
    EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument) << keep;
    EXPECT_THAT(st.message(), HasSubstr("corrupt or truncated zip archive")) << keep;
  }
}

TEST(TorchZipLoader, RefusesStorageShorterThanThePickleClaims) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  TensorList t = FixtureTensors(dir);
  t[0].second.data.resize(t[0].second.data.size() / 2);
  absl::Status st = LoadStatus(WriteTorchZip("short.pth", t));
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("the pickle claims"));
}

TEST(TorchZipLoader, RefusesNonZipAndLegacyFiles) {
  std::string junk = TempFile("junk.bin");
  WriteFileBytes(junk, std::string(4096, '\x37'));
  absl::Status st = LoadStatus(junk);
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("not a checkpoint"));

  std::string legacy = TempFile("legacy.pt");
  WriteFileBytes(legacy, std::string("\x80\x02\x8a\x0a\x6c\xfc\x9c\x46\xf9\x20\x6a\xa8\x50\x19.", 15));
  st = LoadStatus(legacy);
  EXPECT_THAT(st.message(), HasSubstr("legacy (pre-1.6) torch.save format"));

  std::string empty = TempFile("empty.pth");
  WriteFileBytes(empty, "");
  EXPECT_EQ(LoadStatus(empty).code(), absl::StatusCode::kInvalidArgument);

  EXPECT_EQ(LoadStatus(TempFile("does-not-exist.pth")).code(), absl::StatusCode::kNotFound);
}

TEST(StateDictLoader, NamesMissingKeys) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  TensorList t = FixtureTensors(dir);
  for (auto it = t.begin(); it != t.end(); ++it) {
    if (it->first == "decoder.refinenet2.conv_out.bias") {
      t.erase(it);
      break;
    }
  }
  absl::Status st = LoadStatus(WriteSafetensorsFile("missing.safetensors", t));
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("missing key(s) for the tiny network: "
                                      "decoder.refinenet2.conv_out.bias"));
}

TEST(StateDictLoader, NamesUnexpectedKeys) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  TensorList t = FixtureTensors(dir);
  FakeTensor extra;
  extra.shape = {2};
  extra.data.assign(8, '\0');
  t.emplace_back("decoder.extra_head.weight", extra);
  absl::Status st = LoadStatus(WriteSafetensorsFile("unexpected.safetensors", t));
  EXPECT_THAT(st.message(), HasSubstr("unexpected key(s): decoder.extra_head.weight"));
}

TEST(StateDictLoader, NamesShapeMismatchWithBothShapes) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  TensorList t = FixtureTensors(dir);
  for (auto& [name, f] : t) {
    if (name == "decoder.refinenet2.conv_out.bias") {
      f.shape = {9};
      f.data.assign(36, '\0');
    }
  }
  absl::Status st = LoadStatus(WriteSafetensorsFile("shape.safetensors", t));
  EXPECT_THAT(st.message(), HasSubstr("shape mismatch for key decoder.refinenet2.conv_out.bias: "
                                      "checkpoint has [9], the network expects [8]"));
}

TEST(SafetensorsLoader, RefusesUnknownDtype) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  std::string bytes = testing::ReadFileBytes(dir + "/model.safetensors");
  size_t at = bytes.find("\"F32\"");
  ASSERT_NE(at, std::string::npos);
  bytes.replace(at, 5, "\"F8E\"");  // same length: the header stays valid JSON
  std::string path = TempFile("f8.safetensors");
  WriteFileBytes(path, bytes);
  absl::Status st = LoadStatus(path);
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("has dtype F8E, which the loader does not know"));
}

TEST(SafetensorsLoader, RefusesTruncatedFileAndBadHeader) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  std::string bytes = testing::ReadFileBytes(dir + "/model.safetensors");
  std::string path = TempFile("cut.safetensors");
  WriteFileBytes(path, bytes.substr(0, bytes.size() - 1000));
  absl::Status st = LoadStatus(path);
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("truncated"));

  std::string bad = bytes;
  bad[20] = '\x01';  // a control character inside the JSON header
  WriteFileBytes(path, bad);
  st = LoadStatus(path);
  EXPECT_THAT(st.message(), HasSubstr("bad safetensors file: invalid JSON"));
}

// A safetensors file by hand: the 8-byte little-endian header length, the header, the data.
std::string SafetensorsBytes(const std::string& header, size_t data_bytes) {
  std::string out;
  for (int k = 0; k < 8; ++k) out.push_back(static_cast<char>(header.size() >> (8 * k)));
  return out + header + std::string(data_bytes, '\0');
}

absl::Status ReadSafetensorsHeader(const std::string& name, const std::string& header) {
  const std::string path = TempFile(name + ".safetensors");
  WriteFileBytes(path, SafetensorsBytes(header, 16));
  return ReadStateDict(path).status();
}

TEST(SafetensorsLoader, HeaderNestingDuplicatesAndIntegersAreChecked) {
  const std::string entry = R"({"dtype":"F32","shape":[2,2],"data_offsets":[0,16]})";
  // The control: the same header well formed loads.
  EXPECT_TRUE(ReadSafetensorsHeader("ok", "{\"a\":" + entry + "}").ok());
  // Nesting past the limit (8) is refused, not built.
  absl::Status st = ReadSafetensorsHeader(
      "deep", "{\"__metadata__\":" + std::string(20, '[') + std::string(20, ']') + "}");
  EXPECT_THAT(st.message(), HasSubstr("bad safetensors file: invalid JSON: nesting deeper"));
  // A key twice in one object is ambiguous: refused, in the header and inside an entry.
  st = ReadSafetensorsHeader("dup", "{\"a\":" + entry + ",\"a\":" + entry + "}");
  EXPECT_THAT(st.message(), HasSubstr("invalid JSON: duplicate key"));
  st = ReadSafetensorsHeader(
      "dup_inner", R"({"a":{"dtype":"F32","dtype":"F16","shape":[2],"data_offsets":[0,8]}})");
  EXPECT_THAT(st.message(), HasSubstr("invalid JSON: duplicate key"));
  // Offsets are read exactly up to 2^64 - 1 (then refused for the data the file lacks).
  st = ReadSafetensorsHeader(
      "huge", R"({"a":{"dtype":"F32","shape":[2,2],"data_offsets":[0,18446744073709551615]}})");
  EXPECT_THAT(st.message(), HasSubstr("ends at byte 18446744073709551615 of 16 data bytes"));
  st = ReadSafetensorsHeader(
      "negative", R"({"a":{"dtype":"F32","shape":[2,2],"data_offsets":[-1,16]}})");
  EXPECT_THAT(st.message(), HasSubstr("entry a has bad data_offsets"));
  st = ReadSafetensorsHeader(
      "fraction", R"({"a":{"dtype":"F32","shape":[2.0,2],"data_offsets":[0,16]}})");
  EXPECT_THAT(st.message(), HasSubstr("entry a has a bad shape"));
}

TEST(SafetensorsLoader, ConvertedFileRoundTripsEveryTensor) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  std::string out = TempFile("converted.safetensors");
  ASSERT_TRUE(ConvertCheckpointToSafetensors(dir + "/checkpoint.pth", out).ok());
  auto a = ReadStateDict(dir + "/checkpoint.pth");
  auto b = ReadStateDict(out);
  ASSERT_TRUE(a.ok() && b.ok());
  ASSERT_EQ(a->tensors.size(), b->tensors.size());
  for (const auto& [name, t] : a->tensors) {
    const TensorRecord* u = b->Find(name);
    ASSERT_NE(u, nullptr) << name;
    EXPECT_EQ(u->shape, t.shape);
    std::string x(t.numel() * DTypeSize(t.dtype), '\0'), y(x.size(), '\0');
    t.CopyContiguous(reinterpret_cast<uint8_t*>(x.data()));
    u->CopyContiguous(reinterpret_cast<uint8_t*>(y.data()));
    EXPECT_EQ(x, y) << name;
  }
  EXPECT_EQ(b->metadata.at("sm4depth_variant"), "tiny");
}

TEST(ConvertCheckpoint, RefusesAFileThatWouldNotLoad) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  TensorList t = FixtureTensors(dir);
  t.pop_back();
  std::string out = TempFile("never.safetensors");
  absl::Status st = ConvertCheckpointToSafetensors(WriteTorchZip("partial.pth", t), out);
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("missing key"));
}

// The CLI turns every one of these into a one-line error and exit code 2.
TEST(CliBadCheckpoints, InfoAndInferExitTwoWithOneLineForEveryBadFile) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  std::vector<std::pair<std::string, std::string>> files;  // path, expected message part
  TorchZipOptions hostile;
  hostile.extra_global = "os system";
  files.emplace_back(WriteTorchZip("cli_hostile.pth", FixtureTensors(dir), hostile),
                     "not on the allow-list");
  TensorList complex = FixtureTensors(dir);
  complex[1].second.storage_type = "ComplexFloatStorage";
  files.emplace_back(WriteTorchZip("cli_complex.pth", complex), "unsupported tensor dtype");
  std::string bytes = testing::ReadFileBytes(dir + "/checkpoint.pth");
  std::string cut = TempFile("cli_cut.pth");
  WriteFileBytes(cut, bytes.substr(0, bytes.size() / 3));
  files.emplace_back(cut, "corrupt or truncated zip");
  std::string junk = TempFile("cli_junk.bin");
  WriteFileBytes(junk, std::string(5000, 'z'));
  files.emplace_back(junk, "not a checkpoint");
  TensorList missing = FixtureTensors(dir);
  missing.erase(missing.begin() + 200);
  files.emplace_back(WriteTorchZip("cli_missing.pth", missing), "missing key(s)");
  TensorList extra = FixtureTensors(dir);
  extra.push_back(extra.back());
  extra.back().first = "pst.extra.bias";
  files.emplace_back(WriteTorchZip("cli_extra.pth", extra), "unexpected key(s): pst.extra.bias");
  TensorList shape = FixtureTensors(dir);
  for (auto& [name, f] : shape) {
    if (name == "decoder.refinenet3.conv_out.bias") {
      f.shape = {13};
      f.data.assign(52, '\0');
    }
  }
  files.emplace_back(WriteTorchZip("cli_shape.pth", shape), "shape mismatch for key");
  std::string f8 = testing::ReadFileBytes(dir + "/model.safetensors");
  f8.replace(f8.find("\"F32\""), 5, "\"F8E\"");
  std::string f8_path = TempFile("cli_f8.safetensors");
  WriteFileBytes(f8_path, f8);
  files.emplace_back(f8_path, "which the loader does not know");

  const std::string cli = testing::BinaryDir() + "/sm4depth";
  for (const auto& [path, part] : files) {
    for (const std::string& cmd :
         {cli + " info " + path,
          cli + " infer --checkpoint " + path + " --image " + dir +
              "/aloe_left.png --fx 1000 --fy 1000 --out " + TempFile("x.pfm")}) {
      std::string out;
      int rc = testing::RunCommand(cmd, &out);
      EXPECT_EQ(rc, 2) << cmd << "\n" << out;
      EXPECT_NE(out.find(part), std::string::npos) << cmd << "\n" << out;
      EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 1) << out;
    }
  }
}

}  // namespace
}  // namespace sm4depth
