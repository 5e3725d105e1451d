#include "server_process.h"

#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <regex>
#include <thread>

#include "test_support.h"

extern char** environ;

namespace sm4depth::testing {

ServerProcess::ServerProcess(const std::vector<std::string>& args, const std::string& name,
                             const std::vector<std::string>& prefix) {
  log_path_ = MakeTempDir("server-" + name) + "/server.log";
  const std::string binary = BinaryDir() + "/sm4depth-server";
  std::vector<std::string> all = prefix;
  for (const char* a : {"--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"}) {
    if (all.size() == prefix.size()) all.push_back(binary);
    all.push_back(a);
  }
  all.insert(all.end(), args.begin(), args.end());
  std::vector<char*> argv;
  for (auto& a : all) argv.push_back(a.data());
  argv.push_back(nullptr);
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_addopen(&actions, 1, "/dev/null", O_WRONLY, 0);
  posix_spawn_file_actions_addopen(&actions, 2, log_path_.c_str(), O_WRONLY | O_CREAT | O_TRUNC,
                                   0644);
  if (posix_spawnp(&pid_, all.front().c_str(), &actions, nullptr, argv.data(), environ) != 0) {
    pid_ = -1;
  }
  posix_spawn_file_actions_destroy(&actions);
  if (pid_ <= 0) return;
  const std::regex listening(R"(\(port (\d+)\), metrics on port (\d+))");
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(120);
  while (std::chrono::steady_clock::now() < deadline) {
    const std::string text = log();
    std::smatch m;
    if (text.find("SERVING") != std::string::npos && std::regex_search(text, m, listening)) {
      port_ = std::stoi(m[1]);
      metrics_port_ = std::stoi(m[2]);
      return;
    }
    int status = 0;
    if (::waitpid(pid_, &status, WNOHANG) == pid_) {
      pid_ = -1;
      return;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
}

ServerProcess::~ServerProcess() {
  if (pid_ > 0) Stop(SIGKILL);
}

std::string ServerProcess::log() const { return ReadFileBytes(log_path_); }

int ServerProcess::Stop(int signal) {
  if (pid_ <= 0) return -1;
  ::kill(pid_, signal);
  int status = 0;
  ::waitpid(pid_, &status, 0);
  pid_ = -1;
  return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
}

}  // namespace sm4depth::testing
