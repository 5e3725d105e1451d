// The service's programs run on jemalloc with one arena and no purging
// (include/sm4depth/process_allocator.h): checked in this program (linked like them), in the
// server's log and in the CLI's dynamic section.
#include "sm4depth/process_allocator.h"

#include <gtest/gtest.h>

#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <vector>

#include "server_process.h"
#include "test_support.h"

namespace sm4depth {
namespace {

TEST(ProcessAllocator, MallocNewAndAlignedAllocationAreJemallocsWithItsSettings) {
  const HeapState before = ProcessHeapState();
  ASSERT_TRUE(before.jemalloc) << before.description;
  EXPECT_NE(before.description.find("(1 arena, freed memory kept)"), std::string::npos)
      << before.description;
  // LibTorch allocates with posix_memalign, protobuf and OpenCV with new and malloc: each must
  // land in jemalloc's statistics.
  constexpr size_t kBytes = 32 << 20;
  void* aligned = nullptr;
  ASSERT_EQ(posix_memalign(&aligned, 64, kBytes), 0);
  std::memset(aligned, 1, kBytes);
  auto vec = std::make_unique<std::vector<char>>(kBytes, 2);
  void* plain = std::malloc(kBytes);
  std::memset(plain, 3, kBytes);
  const HeapState during = ProcessHeapState();
  // Within 1 MiB: jemalloc's totals lag by what sits in thread caches.
  EXPECT_GE(during.allocated_bytes - before.allocated_bytes,
            static_cast<int64_t>(3 * kBytes) - (1 << 20));
  EXPECT_GE(during.resident_bytes, during.allocated_bytes);
  std::free(plain);
  vec.reset();
  std::free(aligned);
  const HeapState after = ProcessHeapState();
  EXPECT_LE(after.allocated_bytes - before.allocated_bytes, static_cast<int64_t>(kBytes / 4));
  // Freed pages are kept (no purging): resident does not drop with the bytes in use.
  EXPECT_GE(after.resident_bytes, during.resident_bytes - static_cast<int64_t>(kBytes / 4));
}

TEST(ProcessAllocator, TheServerSaysItRunsOnJemalloc) {
  testing::ServerProcess server({"--random-weights", "tiny:1"}, "allocator");
  ASSERT_TRUE(server.ok()) << server.log();
  EXPECT_NE(server.log().find("heap: jemalloc "), std::string::npos) << server.log();
  EXPECT_NE(server.log().find("(1 arena, freed memory kept)"), std::string::npos) << server.log();
}

TEST(ProcessAllocator, TheCliLoadsJemallocBeforeLibc) {
  // The dynamic linker resolves malloc in the order of the program's NEEDED entries: libjemalloc
  // must come before libc, or glibc's malloc serves the CLI.
  const std::string cmd = "readelf -d " + testing::BinaryDir() + "/sm4depth" + " 2>&1";
  FILE* pipe = popen(cmd.c_str(), "r");
  ASSERT_NE(pipe, nullptr);
  std::string out;
  char buf[4096];
  while (size_t n = fread(buf, 1, sizeof(buf), pipe)) out.append(buf, n);
  ASSERT_EQ(pclose(pipe), 0) << out;
  const size_t jemalloc = out.find("[libjemalloc.so.2]"), libc = out.find("[libc.so.6]");
  ASSERT_NE(jemalloc, std::string::npos) << out;
  ASSERT_NE(libc, std::string::npos) << out;
  EXPECT_LT(jemalloc, libc) << out;
}

}  // namespace
}  // namespace sm4depth
