// Output files: whole or not at all for regular files; devices, pipes and links kept as they are.
#include "sm4depth/atomic_file.h"

#include <gtest/gtest.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/sysmacros.h>
#include <unistd.h>

#include <csignal>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <string>
#include <thread>

#include "absl/strings/match.h"
#include "test_support.h"

namespace sm4depth {
namespace {

namespace fs = std::filesystem;

std::string Read(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

TEST(AtomicFile, ReplacesARegularFileWholeAndLeavesNoTemporary) {
  const std::string dir = testing::MakeTempDir("atomic-regular");
  const std::string path = dir + "/out.json";
  ASSERT_TRUE(WriteFileAtomically(path, "old").ok());
  ASSERT_TRUE(WriteFileAtomically(path, "new bytes").ok());
  EXPECT_EQ(Read(path), "new bytes");
  int entries = 0;
  for (const auto& e : fs::directory_iterator(dir)) entries += e.exists();
  EXPECT_EQ(entries, 1);
}

TEST(AtomicFile, ASymbolicLinkStaysALinkAndTheFileItNamesIsReplaced) {
  const std::string dir = testing::MakeTempDir("atomic-link");
  fs::create_directory(dir + "/real");
  ASSERT_TRUE(WriteFileAtomically(dir + "/real/depth.csv", "old").ok());
  fs::create_symlink("real/depth.csv", dir + "/link.csv");
  ASSERT_TRUE(CheckWritable(dir + "/link.csv").ok());
  ASSERT_TRUE(WriteFileAtomically(dir + "/link.csv", "through the link").ok());
  EXPECT_TRUE(fs::is_symlink(dir + "/link.csv"));
  EXPECT_EQ(Read(dir + "/real/depth.csv"), "through the link");
  // The streaming outputs' way: a temporary, then committed.
  const std::string tmp = TemporaryPathFor(dir + "/link.csv");
  EXPECT_EQ(fs::path(tmp).parent_path(), fs::path(dir + "/real")) << tmp;
  { std::ofstream(tmp) << "committed"; }
  ASSERT_TRUE(CommitTemporary(tmp, dir + "/link.csv").ok());
  EXPECT_TRUE(fs::is_symlink(dir + "/link.csv"));
  EXPECT_EQ(Read(dir + "/real/depth.csv"), "committed");
  // A dangling link: the file it names is created.
  fs::create_symlink("real/new.csv", dir + "/dangling.csv");
  ASSERT_TRUE(WriteFileAtomically(dir + "/dangling.csv", "created").ok());
  EXPECT_TRUE(fs::is_symlink(dir + "/dangling.csv"));
  EXPECT_EQ(Read(dir + "/real/new.csv"), "created");
}

TEST(AtomicFile, APipeIsWrittenInPlaceNotReplacedByAFile) {
  const std::string dir = testing::MakeTempDir("atomic-fifo");
  const std::string fifo = dir + "/fifo";
  ASSERT_EQ(::mkfifo(fifo.c_str(), 0644), 0);
  std::string got;
  std::thread reader([&] { got = Read(fifo); });
  ASSERT_TRUE(CheckWritable(fifo).ok());
  EXPECT_TRUE(WriteFileAtomically(fifo, "through the pipe").ok());
  reader.join();
  EXPECT_EQ(got, "through the pipe");
  EXPECT_EQ(fs::status(fifo).type(), fs::file_type::fifo);
  // Committed from a temporary (the preview and CSV): the temporary is not in /dev's place.
  const std::string tmp = TemporaryPathFor(fifo);
  EXPECT_NE(fs::path(tmp).parent_path(), fs::path(dir)) << tmp;
  { std::ofstream(tmp) << "committed"; }
  std::thread reader2([&] { got = Read(fifo); });
  EXPECT_TRUE(CommitTemporary(tmp, fifo).ok());
  reader2.join();
  EXPECT_EQ(got, "committed");
  EXPECT_FALSE(fs::exists(tmp));
  EXPECT_EQ(fs::status(fifo).type(), fs::file_type::fifo);
}

TEST(AtomicFile, DevicesAreWrittenInPlace) {
  // A null device of the test's own (mknod: root only), so that a regression cannot turn the
  // machine's /dev/null into a file; as root it used to become a regular file with the output.
  const std::string dir = testing::MakeTempDir("atomic-device");
  const std::string null = dir + "/null";
  if (::mknod(null.c_str(), S_IFCHR | 0666, makedev(1, 3)) != 0) {
    GTEST_SKIP() << "cannot make a device node here (not root)";
  }
  ASSERT_TRUE(CheckWritable(null).ok());
  EXPECT_TRUE(WriteFileAtomically(null, "discarded").ok());
  EXPECT_EQ(fs::status(null).type(), fs::file_type::character);
  std::string tmp = TemporaryPathFor(null);
  EXPECT_NE(fs::path(tmp).parent_path(), fs::path(dir)) << tmp;
  { std::ofstream(tmp) << "discarded"; }
  EXPECT_TRUE(CommitTemporary(tmp, null).ok());
  EXPECT_EQ(fs::status(null).type(), fs::file_type::character);
  EXPECT_FALSE(fs::exists(tmp));
  // Paths under /dev/ (/dev/stdout, /dev/fd/N) never get a temporary beside them.
  tmp = TemporaryPathFor("/dev/stdout");
  EXPECT_NE(tmp.rfind("/dev/", 0), 0u) << tmp;
  EXPECT_TRUE(absl::EndsWith(TemporaryPathFor("/dev/fd/1.csv"), ".csv"));
}

TEST(AtomicFile, ADirectoryIsRefusedBeforeAndAfter) {
  const std::string dir = testing::MakeTempDir("atomic-dir");
  absl::Status st = CheckWritable(dir);
  EXPECT_EQ(st.message(), "cannot write " + dir + ": Is a directory");
  EXPECT_EQ(WriteFileAtomically(dir, "x").message(), st.message());
  const std::string tmp = TemporaryPathFor(dir + "/x.csv");
  { std::ofstream(tmp) << "x"; }
  fs::create_directory(dir + "/x.csv");
  EXPECT_EQ(CommitTemporary(tmp, dir + "/x.csv").message(),
            "cannot write " + dir + "/x.csv: Is a directory");
  EXPECT_FALSE(fs::exists(tmp));
}

// A full disk or a file size limit is a failure while running (Unavailable: exit 1), and the
// file is left as it was; a bad path is a bad argument (InvalidArgument: exit 2). Disk-full
// errors were InvalidArgument, so `sm4depth video` on a full disk exited 2, "bad input".
TEST(AtomicFile, AFullDiskIsAFailureWhileRunningAndABadPathIsABadArgument) {
  absl::Status full = WriteFileAtomically("/dev/full", "depth");  // every write: ENOSPC
  EXPECT_TRUE(absl::IsUnavailable(full)) << full;
  EXPECT_EQ(full.message(), "cannot write /dev/full: No space left on device");
  absl::Status missing = WriteFileAtomically("/nonexistent-dir/x.pfm", "depth");
  EXPECT_TRUE(absl::IsInvalidArgument(missing)) << missing;
  EXPECT_TRUE(absl::IsInvalidArgument(WriteError("x", EACCES)));
  EXPECT_TRUE(absl::IsInvalidArgument(WriteError("x", EROFS)));
  for (int err : {ENOSPC, EDQUOT, EFBIG, EIO, 0}) {
    EXPECT_TRUE(absl::IsUnavailable(WriteError("x", err))) << err;
  }

  // A file size limit (ulimit -f) reached part-way: EFBIG, and the old file stays whole.
  const std::string dir = testing::MakeTempDir("atomic-fsize");
  const std::string path = dir + "/depth.pfm";
  ASSERT_TRUE(WriteFileAtomically(path, "old").ok());
  struct rlimit saved;
  ASSERT_EQ(::getrlimit(RLIMIT_FSIZE, &saved), 0);
  auto* old_handler = std::signal(SIGXFSZ, SIG_IGN);
  struct rlimit small = saved;
  small.rlim_cur = 4096;
  ASSERT_EQ(::setrlimit(RLIMIT_FSIZE, &small), 0);
  absl::Status big = WriteFileAtomically(path, std::string(64 * 1024, 'x'));
  ::setrlimit(RLIMIT_FSIZE, &saved);
  std::signal(SIGXFSZ, old_handler);
  EXPECT_TRUE(absl::IsUnavailable(big)) << big;
  EXPECT_EQ(big.message(), "cannot write " + path + ": File too large");
  EXPECT_EQ(Read(path), "old");
  EXPECT_FALSE(fs::exists(TemporaryPathFor(path)));
}

}  // namespace
}  // namespace sm4depth
