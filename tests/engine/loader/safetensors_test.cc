#include "engine/loader/safetensors.h"

#include <cstring>
#include <filesystem>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "engine/core/dtype.h"
#include "engine/core/random.h"
#include "gmock/gmock.h"
#include "gtest/gtest.h"
#include "tests/engine/loader/test_util.h"

namespace blurr {
namespace {

using loader_test::MakeTempDir;
using loader_test::RawSafetensors;
using loader_test::WriteFile;
using ::testing::HasSubstr;

Tensor RandomTensor(DType dtype, Shape shape, uint64_t seed) {
  Tensor t = *Tensor::Host(dtype, shape);
  std::vector<float> values(t.numel());
  Rng rng(seed);
  rng.FillNormal(values.data(), values.size(), 1.0f);
  ConvertFromFloat(values.data(), dtype, t.raw(), values.size());
  return t;
}

bool SameBytes(const Tensor& a, const Tensor& b) {
  return a.dtype() == b.dtype() && a.shape() == b.shape() && std::memcmp(a.raw(), b.raw(), a.nbytes()) == 0;
}

absl::Status OpenStatus(const std::string& path) { return SafetensorsFile::Open(path).status(); }

// A one-tensor file "x": F32[4] over 16 data bytes, with the given header tweaks.
std::string OneTensorFile(absl::string_view entry, size_t data_bytes = 16) {
  return RawSafetensors(absl::StrCat("{\"x\":", entry, "}"), std::string(data_bytes, '\1'));
}

TEST(SafetensorsTest, WriteThenReadEveryDtypeZeroCopy) {
  const std::string path = MakeTempDir() + "/t.safetensors";
  std::vector<std::pair<std::string, Tensor>> tensors = {
      {"a.f32", RandomTensor(DType::kF32, {3, 5}, 1)},
      {"b.bf16", RandomTensor(DType::kBF16, {7}, 2)},
      {"c.f16", RandomTensor(DType::kF16, {2, 2, 3}, 3)},
      {"d.empty", RandomTensor(DType::kF32, {0, 4}, 4)},
  };
  ASSERT_TRUE(WriteSafetensors(path, tensors, {{"format", "pt"}, {"note", "hello"}}).ok());
  ASSERT_FALSE(std::filesystem::exists(path + ".tmp"));

  auto file = SafetensorsFile::Open(path);
  ASSERT_TRUE(file.ok()) << file.status();
  EXPECT_EQ((*file)->header_json().size() % 8, 0u);
  EXPECT_EQ((*file)->metadata(), (SafetensorsMetadata{{"format", "pt"}, {"note", "hello"}}));
  ASSERT_EQ((*file)->entries().size(), tensors.size());
  for (const auto& [name, expected] : tensors) {
    auto t = (*file)->Get(name);
    ASSERT_TRUE(t.ok()) << t.status();
    EXPECT_TRUE(SameBytes(*t, expected)) << name;
    // Zero copy: every tensor views the one mapped data section, aligned to its element size.
    EXPECT_EQ(t->storage(), (*(*file)->Get("a.f32")).storage()) << name;
    EXPECT_EQ(reinterpret_cast<uintptr_t>(t->raw()) % DTypeSize(t->dtype()), 0u) << name;
  }
  EXPECT_EQ((*file)->Find("b.bf16")->dtype_name, "BF16");
  EXPECT_EQ((*file)->Find("nope"), nullptr);
  EXPECT_TRUE(absl::IsNotFound((*file)->Get("nope").status()));
}

TEST(SafetensorsTest, TensorsOutliveTheFileObject) {
  const std::string path = MakeTempDir() + "/t.safetensors";
  const Tensor expected = RandomTensor(DType::kF32, {64, 64}, 9);
  ASSERT_TRUE(WriteSafetensors(path, {{{"w", expected}}}, {}).ok());
  Tensor view;
  {
    auto file = SafetensorsFile::Open(path);
    ASSERT_TRUE(file.ok()) << file.status();
    view = *(*file)->Get("w");
  }
  EXPECT_TRUE(SameBytes(view, expected));
}

TEST(SafetensorsTest, StreamingWriterAcceptsPiecesAndChecksByteCounts) {
  const std::string dir = MakeTempDir();
  const std::vector<SafetensorsTensorInfo> infos = {{"a", DType::kF32, {10}}, {"b", DType::kU8, {3}}};
  std::vector<float> a(10);
  for (int i = 0; i < 10; ++i) a[i] = 0.5f * i - 1.0f;
  const unsigned char b[3] = {7, 8, 9};
  auto produce = [&](size_t i, SafetensorsSink& sink) -> absl::Status {
    if (i == 0) {
      for (int k = 0; k < 10; k += 3) {
        if (auto s = sink.Append(a.data() + k, sizeof(float) * std::min(3, 10 - k)); !s.ok()) return s;
      }
      return absl::OkStatus();
    }
    return sink.Append(b, 3);
  };
  ASSERT_TRUE(WriteSafetensorsStreaming(dir + "/s.safetensors", infos, {}, produce).ok());
  auto file = SafetensorsFile::Open(dir + "/s.safetensors");
  ASSERT_TRUE(file.ok()) << file.status();
  auto ta = (*file)->Get("a");
  ASSERT_TRUE(ta.ok());
  EXPECT_EQ(std::memcmp(ta->raw(), a.data(), 40), 0);
  // U8 is valid in the file but not readable as a weight.
  EXPECT_THAT((*file)->Get("b").status().message(), HasSubstr("dtype U8, which is not supported"));

  // A producer that writes too few bytes fails the write and leaves nothing behind.
  absl::Status s = WriteSafetensorsStreaming(dir + "/short.safetensors", infos, {},
                                             [&](size_t, SafetensorsSink& sink) { return sink.Append(b, 1); });
  EXPECT_THAT(s.message(), HasSubstr("producer wrote 1 bytes for tensor 'a', expected 40"));
  EXPECT_FALSE(std::filesystem::exists(dir + "/short.safetensors"));
  EXPECT_FALSE(std::filesystem::exists(dir + "/short.safetensors.tmp"));
}

TEST(SafetensorsTest, WriterRejectsDuplicateAndReservedNames) {
  const std::string dir = MakeTempDir();
  const Tensor t = RandomTensor(DType::kF32, {2}, 1);
  EXPECT_THAT(WriteSafetensors(dir + "/d.safetensors", {{{"x", t}, {"x", t}}}, {}).message(), HasSubstr("'x' given twice"));
  EXPECT_FALSE(WriteSafetensors(dir + "/m.safetensors", {{{"__metadata__", t}}}, {}).ok());
}

TEST(SafetensorsTest, UnpaddedHeaderGivesAlignedCopies) {
  // Header of odd length: the F32 data starts at an odd address; Get must still return correct values.
  const float values[3] = {1.5f, -2.25f, 3.0f};
  std::string data(reinterpret_cast<const char*>(values), sizeof(values));
  const std::string header = R"({"x":{"dtype":"F32","shape":[3],"data_offsets":[0,12]}})";
  ASSERT_NE((8 + header.size()) % 4, 0u);
  const std::string path = MakeTempDir() + "/u.safetensors";
  WriteFile(path, RawSafetensors(header, data));
  auto file = SafetensorsFile::Open(path);
  ASSERT_TRUE(file.ok()) << file.status();
  auto t = (*file)->Get("x");
  ASSERT_TRUE(t.ok()) << t.status();
  EXPECT_EQ(reinterpret_cast<uintptr_t>(t->raw()) % 4, 0u);
  EXPECT_EQ(t->data<float>()[0], 1.5f);
  EXPECT_EQ(t->data<float>()[1], -2.25f);
  EXPECT_EQ(t->data<float>()[2], 3.0f);
}

class CorruptSafetensorsTest : public ::testing::Test {
 protected:
  void SetUp() override { path_ = MakeTempDir() + "/bad.safetensors"; }
  // Writes `bytes` and returns the error of opening them.
  std::string OpenError(absl::string_view bytes) {
    WriteFile(path_, bytes);
    absl::Status s = OpenStatus(path_);
    EXPECT_FALSE(s.ok());
    EXPECT_THAT(s.message(), HasSubstr(path_)) << "errors name the file";
    return std::string(s.message());
  }
  std::string path_;
};

TEST_F(CorruptSafetensorsTest, ShorterThanTheLengthField) {
  EXPECT_THAT(OpenError("abc"), HasSubstr("the file is 3 bytes, shorter than the 8-byte header length"));
  EXPECT_THAT(OpenError(""), HasSubstr("the file is 0 bytes"));
}

TEST_F(CorruptSafetensorsTest, HeaderLengthBeyondTheFile) {
  EXPECT_THAT(OpenError(RawSafetensors("{}", "", /*header_length=*/1000)),
              HasSubstr("header length 1000 exceeds the 2 bytes after the length field"));
  EXPECT_THAT(OpenError(RawSafetensors("{}", "", /*header_length=*/int64_t{1} << 62)), HasSubstr("exceeds"));
}

TEST_F(CorruptSafetensorsTest, TruncatedData) {
  // A valid file cut short: the last tensor runs past the end.
  const std::string header = R"({"x":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}})";
  EXPECT_THAT(OpenError(RawSafetensors(header, std::string(10, '\0'))),
              HasSubstr("tensor 'x' [0, 16) lies beyond the 10-byte data section"));
}

TEST_F(CorruptSafetensorsTest, BadJsonHeader) {
  EXPECT_THAT(OpenError(RawSafetensors(R"({"x": {"dtype": "F32", )", "")), HasSubstr("bad header JSON"));
  EXPECT_THAT(OpenError(RawSafetensors("[1, 2]", "")), HasSubstr("the header is not a JSON object"));
  EXPECT_THAT(OpenError(RawSafetensors(R"({"x": 5})", "")), HasSubstr("tensor 'x': entry is not a JSON object"));
}

TEST_F(CorruptSafetensorsTest, OverlappingOffsets) {
  const std::string header =
      R"({"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]},"b":{"dtype":"F32","shape":[4],"data_offsets":[8,24]}})";
  EXPECT_THAT(OpenError(RawSafetensors(header, std::string(24, '\0'))),
              HasSubstr("tensors 'a' [0, 16) and 'b' [8, 24) overlap"));
}

TEST_F(CorruptSafetensorsTest, OffsetsOutOfRange) {
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"F32","shape":[4],"data_offsets":[16,32]})")),
              HasSubstr("tensor 'x' [16, 32) lies beyond the 16-byte data section"));
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"F32","shape":[4],"data_offsets":[-1,15]})")),
              HasSubstr("are not non-negative integers"));
}

TEST_F(CorruptSafetensorsTest, BeginAfterEnd) {
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"F32","shape":[0],"data_offsets":[16,0]})")),
              HasSubstr("tensor 'x': data_offsets [16,0]: begin > end"));
}

TEST_F(CorruptSafetensorsTest, SizeMismatch) {
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"F32","shape":[2],"data_offsets":[0,16]})")),
              HasSubstr("tensor 'x': data_offsets [0,16] span 16 bytes but F32[2] needs 8"));
}

TEST_F(CorruptSafetensorsTest, GapsAndTrailingBytesAreRejected) {
  const std::string header =
      R"({"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"b":{"dtype":"F32","shape":[1],"data_offsets":[8,12]}})";
  EXPECT_THAT(OpenError(RawSafetensors(header, std::string(12, '\0'))),
              HasSubstr("gap of 4 unused bytes before tensor 'b' [8, 12)"));
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"F32","shape":[4],"data_offsets":[0,16]})", 20)),
              HasSubstr("the tensors cover 16 bytes of a 20-byte data section"));
}

TEST_F(CorruptSafetensorsTest, BadShapes) {
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"F32","shape":[-4],"data_offsets":[0,16]})")),
              HasSubstr("has a dimension that is not a non-negative integer"));
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"F32","shape":[2.5],"data_offsets":[0,16]})")),
              HasSubstr("not a non-negative integer"));
  // Each dim fits, the product does not.
  EXPECT_THAT(OpenError(OneTensorFile(
                  R"({"dtype":"F32","shape":[4294967296,4294967296,16],"data_offsets":[0,16]})")),
              HasSubstr("overflows"));
  // numel fits int64 but the byte count does not fit 64 bits.
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"F32","shape":[4611686018427387904],"data_offsets":[0,16]})")),
              HasSubstr("overflows"));
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"F32","shape":[18446744073709551615],"data_offsets":[0,16]})")),
              HasSubstr("overflows"));
}

TEST_F(CorruptSafetensorsTest, UnknownDtypeAndMissingFields) {
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"Q4","shape":[4],"data_offsets":[0,16]})")),
              HasSubstr("tensor 'x': unknown dtype 'Q4'"));
  EXPECT_THAT(OpenError(OneTensorFile(R"({"shape":[4],"data_offsets":[0,16]})")), HasSubstr("\"dtype\""));
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"F32","data_offsets":[0,16]})")), HasSubstr("\"shape\""));
  EXPECT_THAT(OpenError(OneTensorFile(R"({"dtype":"F32","shape":[4],"data_offsets":[0]})")), HasSubstr("data_offsets"));
}

TEST_F(CorruptSafetensorsTest, DuplicateNamesAndBadMetadata) {
  const std::string dup =
      R"({"x":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"x":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}})";
  EXPECT_THAT(OpenError(RawSafetensors(dup, std::string(8, '\0'))), HasSubstr("tensor 'x' appears twice"));
  EXPECT_THAT(OpenError(RawSafetensors(R"({"__metadata__":{"a":1}})", "")),
              HasSubstr("__metadata__ value of 'a' is not a string"));
}

TEST(SafetensorsTest, UnsupportedDtypeIsReadableOnlyAsAnError) {
  const std::string path = MakeTempDir() + "/i64.safetensors";
  WriteFile(path, OneTensorFile(R"({"dtype":"I64","shape":[2],"data_offsets":[0,16]})"));
  auto file = SafetensorsFile::Open(path);
  ASSERT_TRUE(file.ok()) << file.status();
  absl::Status s = (*file)->Get("x").status();
  EXPECT_TRUE(absl::IsInvalidArgument(s));
  EXPECT_THAT(s.message(), HasSubstr("tensor 'x' has dtype I64, which is not supported (supported: F32, BF16, F16)"));
}

TEST(SafetensorsTest, MissingFileIsNotFound) {
  EXPECT_TRUE(absl::IsNotFound(OpenStatus(MakeTempDir() + "/absent.safetensors")));
}

// --- Sharded sets ------------------------------------------------------------------------------

class ShardedSetTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = MakeTempDir();
    a_ = RandomTensor(DType::kF32, {4, 4}, 1);
    b_ = RandomTensor(DType::kBF16, {8}, 2);
    c_ = RandomTensor(DType::kF32, {3}, 3);
    ASSERT_TRUE(WriteSafetensors(dir_ + "/s1.safetensors", {{{"a", a_}, {"b", b_}}}, {}).ok());
    ASSERT_TRUE(WriteSafetensors(dir_ + "/s2.safetensors", {{{"c", c_}}}, {}).ok());
  }
  void WriteIndex(absl::string_view weight_map) {
    WriteFile(dir_ + "/model.safetensors.index.json",
              absl::StrCat(R"({"metadata": {"total_size": 92}, "weight_map": )", weight_map, "}"));
  }
  std::string dir_;
  Tensor a_, b_, c_;
};

TEST_F(ShardedSetTest, OpensEachShardOnceAndFindsEveryTensor) {
  WriteIndex(R"({"a": "s1.safetensors", "b": "s1.safetensors", "c": "s2.safetensors"})");
  auto set = SafetensorsSet::OpenDirectory(dir_);
  ASSERT_TRUE(set.ok()) << set.status();
  EXPECT_EQ((*set)->files().size(), 2u);
  EXPECT_EQ((*set)->names(), (std::vector<std::string>{"a", "b", "c"}));
  EXPECT_TRUE(SameBytes(*(*set)->Get("a"), a_));
  EXPECT_TRUE(SameBytes(*(*set)->Get("b"), b_));
  EXPECT_TRUE(SameBytes(*(*set)->Get("c"), c_));
  EXPECT_EQ((*set)->FileOf("a"), (*set)->FileOf("b"));
  EXPECT_NE((*set)->FileOf("a"), (*set)->FileOf("c"));
  EXPECT_TRUE(absl::IsNotFound((*set)->Get("d").status()));
}

TEST_F(ShardedSetTest, SingleFileWinsOverIndex) {
  WriteIndex(R"({"a": "s1.safetensors", "b": "s1.safetensors", "c": "s2.safetensors"})");
  ASSERT_TRUE(WriteSafetensors(dir_ + "/model.safetensors", {{{"only", c_}}}, {}).ok());
  auto set = SafetensorsSet::OpenDirectory(dir_);
  ASSERT_TRUE(set.ok()) << set.status();
  EXPECT_EQ((*set)->names(), (std::vector<std::string>{"only"}));
}

TEST_F(ShardedSetTest, MissingShard) {
  WriteIndex(R"({"a": "s1.safetensors", "b": "s1.safetensors", "c": "s3.safetensors"})");
  absl::Status s = SafetensorsSet::OpenDirectory(dir_).status();
  EXPECT_TRUE(absl::IsNotFound(s)) << s;
  EXPECT_THAT(s.message(), HasSubstr("shard 's3.safetensors' (holding 'c' and 0 more) does not exist"));
}

TEST_F(ShardedSetTest, TensorListedButNotInItsShard) {
  WriteIndex(R"({"a": "s1.safetensors", "b": "s1.safetensors", "c": "s1.safetensors"})");
  EXPECT_THAT(SafetensorsSet::OpenDirectory(dir_).status().message(),
              HasSubstr("tensor 'c' is listed in shard 's1.safetensors' but that shard does not contain it"));
}

TEST_F(ShardedSetTest, TensorInShardButNotListed) {
  WriteIndex(R"({"a": "s1.safetensors", "c": "s2.safetensors"})");
  EXPECT_THAT(SafetensorsSet::OpenDirectory(dir_).status().message(),
              HasSubstr("shard 's1.safetensors' contains tensor 'b', which the index does not list"));
}

TEST_F(ShardedSetTest, BadIndex) {
  WriteFile(dir_ + "/model.safetensors.index.json", "{not json");
  EXPECT_THAT(SafetensorsSet::OpenDirectory(dir_).status().message(), HasSubstr("not valid JSON"));
  WriteFile(dir_ + "/model.safetensors.index.json", R"({"metadata": {}})");
  EXPECT_THAT(SafetensorsSet::OpenDirectory(dir_).status().message(), HasSubstr("no \"weight_map\""));
  WriteIndex(R"({"a": 3})");
  EXPECT_THAT(SafetensorsSet::OpenDirectory(dir_).status().message(), HasSubstr("'a' is not a string"));
  WriteIndex(R"({"a": "../s1.safetensors"})");
  EXPECT_THAT(SafetensorsSet::OpenDirectory(dir_).status().message(), HasSubstr("not a relative path inside"));
  WriteIndex(R"({"a": "/etc/passwd"})");
  EXPECT_THAT(SafetensorsSet::OpenDirectory(dir_).status().message(), HasSubstr("not a relative path inside"));
}

TEST(SafetensorsSetTest, EmptyDirectoryIsNotFound) {
  absl::Status s = SafetensorsSet::OpenDirectory(MakeTempDir()).status();
  EXPECT_TRUE(absl::IsNotFound(s));
  EXPECT_THAT(s.message(), HasSubstr("no model.safetensors or model.safetensors.index.json"));
}

}  // namespace
}  // namespace blurr
