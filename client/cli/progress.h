// Progress of a streaming command on stderr: a bar redrawn in place on a terminal, a plain line
// every few seconds otherwise (logs, CI).
#ifndef SM4DEPTH_CLIENT_CLI_PROGRESS_H_
#define SM4DEPTH_CLIENT_CLI_PROGRESS_H_

#include <chrono>
#include <cstdint>
#include <mutex>
#include <string>

namespace sm4depth::cli {

class ProgressReporter {
 public:
  // total: frames expected, or -1 when unknown (cameras). log_period: how often a plain line is
  // written when stderr is not a terminal.
  ProgressReporter(std::string what, int64_t total,
                   std::chrono::milliseconds log_period = std::chrono::milliseconds(5000));
  void Update(int64_t done, int64_t failed);
  // A line for stderr while the run goes on: on a terminal the bar is cleared first (the line
  // was glued to the end of the bar) and drawn again at the next update.
  void Print(const std::string& line);
  // Inputs that failed before they could be sent (a still that cannot be read): counted as
  // done and failed, so that the bar reaches its total, but not in the rate.
  void CountUnsent(int64_t n);
  // The final state (a newline after the bar).
  void Finish(int64_t done, int64_t failed);

 private:
  // No ETA once finished, also when fewer frames came than expected (a video cut off).
  std::string Line(int64_t done, int64_t failed, double seconds, bool finished = false) const;

  const std::string what_;
  const int64_t total_;
  const bool tty_;
  const std::chrono::milliseconds log_period_;
  const std::chrono::steady_clock::time_point start_;
  std::chrono::steady_clock::time_point last_;
  std::mutex mu_;
  bool drawn_ = false;
  int64_t unsent_ = 0;  // under mu_
  // The counts of the last plain line written: Finish does not repeat it (a log would show the
  // final line twice when the last update came with the last frame).
  int64_t logged_done_ = -1;
  int64_t logged_failed_ = -1;
};

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_PROGRESS_H_
