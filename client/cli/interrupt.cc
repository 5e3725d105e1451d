#include "interrupt.h"

#include <unistd.h>

#include <atomic>
#include <csignal>

namespace sm4depth::cli {
namespace {

std::atomic<int> g_interrupts{0};

void OnSignal(int) {
  const int n = g_interrupts.fetch_add(1) + 1;
  // Only async-signal-safe calls here.
  const char first[] = "\nsm4depth: interrupted: finishing the frames in flight "
                       "(Ctrl-C again to cancel them)\n";
  const char second[] = "\nsm4depth: cancelling the frames in flight\n";
  if (n == 1) {
    (void)!::write(STDERR_FILENO, first, sizeof(first) - 1);
  } else if (n == 2) {
    (void)!::write(STDERR_FILENO, second, sizeof(second) - 1);
  }
}

}  // namespace

void InstallInterruptHandlers() {
  struct sigaction sa {};
  sa.sa_handler = OnSignal;
  sigemptyset(&sa.sa_mask);
  sa.sa_flags = SA_RESTART;  // reads, writes and waits go on; the loops poll the count
  sigaction(SIGINT, &sa, nullptr);
  sigaction(SIGTERM, &sa, nullptr);
  // A closed terminal or ssh session: as SIGTERM (it killed the run with its CSV and preview
  // unwritten, and their temporary files left behind).
  sigaction(SIGHUP, &sa, nullptr);
}

int InterruptCount() { return g_interrupts.load(); }

}  // namespace sm4depth::cli
