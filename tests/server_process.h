// sm4depth-server as a child process, for tests that kill it (SIGKILL, SIGTERM) or run the CLI
// against it: started on free ports, ready once its log says SERVING.
#ifndef SM4DEPTH_TESTS_SERVER_PROCESS_H_
#define SM4DEPTH_TESTS_SERVER_PROCESS_H_

#include <sys/types.h>

#include <string>
#include <vector>

namespace sm4depth::testing {

class ServerProcess {
 public:
  // Starts `sm4depth-server --listen 127.0.0.1:0 --metrics-listen 127.0.0.1:0 ARGS...` and
  // waits (up to 120 s) until it is SERVING; ok() says whether it got there.
  // `prefix`: a command that runs it (`prlimit --nofile=256:256`), looked up on PATH.
  explicit ServerProcess(const std::vector<std::string>& args, const std::string& name = "server",
                         const std::vector<std::string>& prefix = {});
  ~ServerProcess();  // SIGKILL if still running
  ServerProcess(const ServerProcess&) = delete;
  ServerProcess& operator=(const ServerProcess&) = delete;

  bool ok() const { return port_ > 0; }
  int port() const { return port_; }
  int metrics_port() const { return metrics_port_; }
  std::string address() const { return "127.0.0.1:" + std::to_string(port_); }
  pid_t pid() const { return pid_; }
  std::string log() const;

  // Sends the signal and waits for the process; returns its exit code, or 128 + signal.
  int Stop(int signal);

 private:
  pid_t pid_ = -1;
  int port_ = 0;
  int metrics_port_ = 0;
  std::string log_path_;
};

}  // namespace sm4depth::testing

#endif  // SM4DEPTH_TESTS_SERVER_PROCESS_H_
