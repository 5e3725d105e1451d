#include "progress.h"

#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <iostream>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

namespace sm4depth::cli {
namespace {

std::string Clock(double s) {
  const int64_t t = static_cast<int64_t>(s + 0.5);
  if (t >= 3600) return absl::StrFormat("%d:%02d:%02d", t / 3600, (t / 60) % 60, t % 60);
  return absl::StrFormat("%d:%02d", t / 60, t % 60);
}

}  // namespace

ProgressReporter::ProgressReporter(std::string what, int64_t total,
                                   std::chrono::milliseconds log_period)
    : what_(std::move(what)), total_(total), tty_(::isatty(STDERR_FILENO) == 1),
      log_period_(log_period), start_(std::chrono::steady_clock::now()), last_(start_) {}

std::string ProgressReporter::Line(int64_t done, int64_t failed, double seconds,
                                   bool finished) const {
  const double fps = seconds > 0 ? done / seconds : 0;
  done += unsent_;
  failed += unsent_;
  std::string counts = total_ > 0 ? absl::StrCat(done, "/", total_) : absl::StrCat(done);
  std::string s = absl::StrFormat("%s: %s frames, %.2f fps", what_, counts, fps);
  if (failed > 0) absl::StrAppend(&s, ", ", failed, " failed");
  if (!finished && total_ > 0 && fps > 0 && done < total_) {
    absl::StrAppend(&s, ", ETA ", Clock((total_ - done) / fps));
  }
  absl::StrAppend(&s, ", ", Clock(seconds), " elapsed");
  if (tty_ && total_ > 0) {
    constexpr int kWidth = 30;
    const int filled = static_cast<int>(kWidth * std::min<double>(1.0, double(done) / total_));
    s = absl::StrCat("[", std::string(filled, '#'), std::string(kWidth - filled, '-'), "] ", s);
  }
  return s;
}

void ProgressReporter::Update(int64_t done, int64_t failed) {
  std::lock_guard<std::mutex> lock(mu_);
  const auto now = std::chrono::steady_clock::now();
  const auto period = tty_ ? std::chrono::milliseconds(200) : log_period_;
  if (now - last_ < period) return;
  last_ = now;
  const double seconds = std::chrono::duration<double>(now - start_).count();
  if (tty_) {
    std::cerr << "\r\033[K" << Line(done, failed, seconds) << std::flush;
    drawn_ = true;
  } else {
    std::cerr << Line(done, failed, seconds) << "\n";
    logged_done_ = done + unsent_;
    logged_failed_ = failed + unsent_;
  }
}

void ProgressReporter::Print(const std::string& line) {
  std::lock_guard<std::mutex> lock(mu_);
  if (tty_ && drawn_) std::cerr << "\r\033[K";
  std::cerr << line << "\n" << std::flush;
  drawn_ = false;
}

void ProgressReporter::CountUnsent(int64_t n) {
  std::lock_guard<std::mutex> lock(mu_);
  unsent_ += n;
}

void ProgressReporter::Finish(int64_t done, int64_t failed) {
  std::lock_guard<std::mutex> lock(mu_);
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - start_).count();
  if (tty_) {
    std::cerr << "\r\033[K" << Line(done, failed, seconds, /*finished=*/true) << "\n";
  } else if (done + unsent_ > 0 &&
             (done + unsent_ != logged_done_ || failed + unsent_ != logged_failed_)) {
    std::cerr << Line(done, failed, seconds, /*finished=*/true) << "\n";
  }
}

}  // namespace sm4depth::cli
