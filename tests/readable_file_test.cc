// Input files are read whole through one function that says what went wrong in one line
// (include/sm4depth/readable_file.h): a directory, a missing file, one that is too large.
#include "sm4depth/readable_file.h"

#include <gtest/gtest.h>

#include <string>

#include "test_support.h"

namespace sm4depth {
namespace {

TEST(ReadableFile, ReadsAFileWhole) {
  const std::string dir = testing::MakeTempDir("readable");
  std::string bytes(200'000, '\0');
  for (size_t i = 0; i < bytes.size(); ++i) bytes[i] = static_cast<char>(i * 7);
  testing::WriteFileBytes(dir + "/f.bin", bytes);
  auto read = ReadWholeFile(dir + "/f.bin", 1 << 20, "image");
  ASSERT_TRUE(read.ok()) << read.status();
  EXPECT_EQ(*read, bytes);
  // A device reads too (/dev/null: empty).
  auto empty = ReadWholeFile("/dev/null", 10);
  ASSERT_TRUE(empty.ok()) << empty.status();
  EXPECT_TRUE(empty->empty());
}

// TRAP: std::ifstream opens a directory, and reading it threw std::ios_failure through
// istreambuf_iterator: `sm4depth image DIR` aborted.
TEST(ReadableFile, ADirectoryAMissingFileAndATooLargeOneAreOneLineEach) {
  const std::string dir = testing::MakeTempDir("readable-bad");
  auto d = ReadWholeFile(dir, 1 << 20, "image");
  EXPECT_EQ(d.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(d.status().message(), "cannot read image " + dir + ": Is a directory");
  EXPECT_EQ(CheckReadableFile(dir).message(), "cannot read " + dir + ": Is a directory");
  auto missing = ReadWholeFile(dir + "/none.png", 1 << 20, "image");
  EXPECT_EQ(missing.status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(missing.status().message(),
            "cannot read image " + dir + "/none.png: No such file or directory");
  testing::WriteFileBytes(dir + "/big", std::string(1001, 'x'));
  auto big = ReadWholeFile(dir + "/big", 1000, "--token-file");
  EXPECT_EQ(big.status().message(),
            "cannot read --token-file " + dir + "/big: larger than 1000 bytes");
  EXPECT_TRUE(ReadWholeFile(dir + "/big", 1001).ok());
}

}  // namespace
}  // namespace sm4depth
