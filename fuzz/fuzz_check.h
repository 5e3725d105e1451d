// A check that holds in every build type: the fuzzers assert the readers' contracts with it, and
// a failed check aborts, which libFuzzer records as a crash and saves the input.
#ifndef SM4DEPTH_FUZZ_FUZZ_CHECK_H_
#define SM4DEPTH_FUZZ_FUZZ_CHECK_H_

#include <cstdio>
#include <cstdlib>
#include <string>

#include "absl/status/status.h"

#define FUZZ_CHECK(cond)                                                                 \
  do {                                                                                   \
    if (!(cond)) {                                                                       \
      std::fprintf(stderr, "%s:%d: FUZZ_CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
      std::abort();                                                                      \
    }                                                                                    \
  } while (0)

// SM4DEPTH_FUZZ_VERBOSE=1 prints each input's outcome on stderr: run a target on a few files
// (`build-fuzz/bin/zip_fuzzer FILE...`) to see which paths the seeds reach.
inline bool FuzzVerbose() {
  static const bool verbose = std::getenv("SM4DEPTH_FUZZ_VERBOSE") != nullptr;
  return verbose;
}
inline void FuzzLog(const char* target, const absl::Status& status, const std::string& what = "") {
  if (FuzzVerbose()) {
    std::fprintf(stderr, "%s: %s%s%s\n", target, status.ToString().c_str(), what.empty() ? "" : " ",
                 what.c_str());
  }
}

#endif  // SM4DEPTH_FUZZ_FUZZ_CHECK_H_
