#include "test_support.h"

#include <thread>

#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <spawn.h>
#include <unistd.h>
#include <sys/stat.h>
#include <sys/wait.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>

namespace sm4depth::testing {

std::optional<std::string> ParityFixtureDir() {
  std::vector<std::string> candidates;
  if (const char* env = std::getenv("SM4DEPTH_FIXTURE_DIR")) candidates.push_back(env);
  candidates.push_back(std::string(SM4DEPTH_SOURCE_DIR) + "/../shared/fixtures/parity-tiny");
  for (const std::string& c : candidates) {
    struct stat st;
    if (::stat((c + "/manifest.json").c_str(), &st) == 0) return c;
  }
  return std::nullopt;
}

std::string TestDevice() {
  const char* d = std::getenv("SM4DEPTH_TEST_DEVICE");
  return d && *d ? d : "cpu";
}

std::string ReadFileBytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  EXPECT_TRUE(f.good()) << "cannot read " << path;
  std::stringstream ss;
  ss << f.rdbuf();
  return ss.str();
}

void WriteFileBytes(const std::string& path, const std::string& bytes) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  ASSERT_TRUE(f.good()) << "cannot write " << path;
}

std::vector<float> ReadFloats(const std::string& path) {
  std::string bytes = ReadFileBytes(path);
  std::vector<float> v(bytes.size() / sizeof(float));
  std::memcpy(v.data(), bytes.data(), v.size() * sizeof(float));
  return v;
}

std::string MakeTempDir(const std::string& name) {
  const char* base = std::getenv("TEST_TMPDIR");
  std::string root = base ? base : "/tmp";
  std::string templ = root + "/sm4depth-" + name + "-XXXXXX";
  std::vector<char> buf(templ.begin(), templ.end());
  buf.push_back('\0');
  char* dir = ::mkdtemp(buf.data());
  EXPECT_NE(dir, nullptr);
  return dir ? std::string(dir) : root;
}

RelativeError CompareRelative(const float* a, const float* ref, size_t n, double floor) {
  RelativeError e;
  e.count = n;
  double sum = 0;
  for (size_t i = 0; i < n; ++i) {
    double r = std::abs(static_cast<double>(a[i]) - ref[i]) /
               std::max(std::abs(static_cast<double>(ref[i])), floor);
    if (!std::isfinite(r)) r = 1e30;
    sum += r;
    e.max = std::max(e.max, r);
  }
  e.mean = n ? sum / n : 0;
  return e;
}

RelativeError CompareRelative(const cv::Mat& a, const std::vector<float>& ref, double floor) {
  EXPECT_EQ(a.total(), ref.size());
  EXPECT_TRUE(a.isContinuous());
  if (a.total() != ref.size()) return RelativeError{1e30, 1e30, 0};
  return CompareRelative(a.ptr<float>(), ref.data(), ref.size(), floor);
}

double MaxAbsDiff(const float* a, const float* b, size_t n) {
  double m = 0;
  for (size_t i = 0; i < n; ++i) m = std::max(m, std::abs(static_cast<double>(a[i]) - b[i]));
  return m;
}

std::string BinaryDir() { return SM4DEPTH_BINARY_DIR; }

bool WaitForCondition(const std::function<bool()>& pred, std::chrono::milliseconds timeout) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (!pred()) {
    if (std::chrono::steady_clock::now() > deadline) return false;
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  return true;
}

int SpawnLogging(std::vector<std::string> args, const std::string& log) {
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_addopen(&actions, 1, log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  posix_spawn_file_actions_adddup2(&actions, 1, 2);
  pid_t pid = 0;
  const int rc = posix_spawn(&pid, argv[0], &actions, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&actions);
  return rc == 0 ? pid : -1;
}

int RunCommand(const std::string& command, std::string* output) {
  std::string full = command + " 2>&1";
  FILE* p = ::popen(full.c_str(), "r");
  if (p == nullptr) return -1;
  char buf[4096];
  size_t got;
  while ((got = std::fread(buf, 1, sizeof(buf), p)) > 0) {
    if (output) output->append(buf, got);
  }
  int status = ::pclose(p);
  return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
}

// A free TCP port on loopback (bound and released: the one who binds it next is the test).
int FreeLoopbackPort() {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  socklen_t len = sizeof(a);
  int port = 0;
  if (::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof(a)) == 0 &&
      ::getsockname(fd, reinterpret_cast<sockaddr*>(&a), &len) == 0) {
    port = ntohs(a.sin_port);
  }
  ::close(fd);
  return port;
}

// Shell: waits (up to 4 s) until something listens on loopback `port` (its line in
// /proc/net/tcp, state 0A), so that a sender started next finds sm4depth's ?listen=1 there.
std::string WaitUntilListening(int port) {
  char line[64];
  std::snprintf(line, sizeof(line), ":%04X 00000000:0000 0A", port);
  return std::string("for i in $(seq 200); do grep -q '") + line +
         "' /proc/net/tcp && break; sleep 0.02; done; ";
}

}  // namespace sm4depth::testing
