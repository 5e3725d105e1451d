// Shared helpers for the tests: where the parity fixture is, raw float files, error metrics.
#ifndef SM4DEPTH_TESTS_TEST_SUPPORT_H_
#define SM4DEPTH_TESTS_TEST_SUPPORT_H_

#include <gtest/gtest.h>

#include <chrono>
#include <cstdint>
#include <functional>
#include <optional>
#include <string>
#include <vector>

#include <opencv2/core/mat.hpp>

namespace sm4depth::testing {

// ../shared/fixtures/parity-tiny beside the checkout (or $SM4DEPTH_FIXTURE_DIR); nullopt when
// absent, e.g. in a user's own clone.
std::optional<std::string> ParityFixtureDir();

// The path of a file in the fixture; GTEST_SKIP()s the calling test when there is no fixture.
#define SM4DEPTH_REQUIRE_FIXTURE(dir_var)                                               \
  auto dir_var##_opt = ::sm4depth::testing::ParityFixtureDir();                         \
  if (!dir_var##_opt) {                                                                 \
    GTEST_SKIP() << "../shared/fixtures/parity-tiny not found: parity tests skipped"; \
  }                                                                                     \
  const std::string dir_var = *dir_var##_opt

std::vector<float> ReadFloats(const std::string& path);
std::string ReadFileBytes(const std::string& path);
void WriteFileBytes(const std::string& path, const std::string& bytes);
// A fresh directory under the test's temporary directory.
std::string MakeTempDir(const std::string& name);

struct RelativeError {
  double mean = 0;
  double max = 0;
  size_t count = 0;
};
// |a - ref| / max(|ref|, floor), over all elements (sizes must match).
RelativeError CompareRelative(const float* a, const float* ref, size_t n, double floor = 1e-6);
RelativeError CompareRelative(const cv::Mat& a, const std::vector<float>& ref,
                              double floor = 1e-6);
double MaxAbsDiff(const float* a, const float* b, size_t n);

// Polls until pred() holds (true) or the timeout passes (false).
bool WaitForCondition(const std::function<bool()>& pred,
                      std::chrono::milliseconds timeout = std::chrono::seconds(30));

// The device the network tests run on: $SM4DEPTH_TEST_DEVICE (tests/gpu/run.sh sets cuda), else
// cpu.
std::string TestDevice();

// The directory holding the built binaries (sm4depth, sm4depth-server).
std::string BinaryDir();
// Runs a command through /bin/sh; returns the exit code and captures stdout+stderr.
int RunCommand(const std::string& command, std::string* output);
// Starts args[0] with args, stdout and stderr into `log`; the child's pid, or -1.
int SpawnLogging(std::vector<std::string> args, const std::string& log);
// A free TCP port on loopback (bound and released: the one who binds it next is the test).
int FreeLoopbackPort();
// Shell: waits (up to 4 s) until something listens on loopback `port` (its line in
// /proc/net/tcp, state 0A), so that a sender started next finds sm4depth's ?listen=1 there.
std::string WaitUntilListening(int port);

}  // namespace sm4depth::testing

#endif  // SM4DEPTH_TESTS_TEST_SUPPORT_H_
