// Exit codes shared by every sm4depth binary: 0 done, 1 runtime failure, 2 bad arguments or
// bad input. Each failure prints one line naming the problem.
#ifndef SM4DEPTH_CLIENT_CLI_EXIT_CODES_H_
#define SM4DEPTH_CLIENT_CLI_EXIT_CODES_H_

#include <iostream>

#include "absl/status/status.h"

namespace sm4depth::cli {

inline constexpr int kExitOk = 0;
inline constexpr int kExitRuntimeFailure = 1;
inline constexpr int kExitBadInput = 2;

// Bad input (a file, an argument, an image, a checkpoint) versus a failure while running.
inline int ExitCodeFor(const absl::Status& status) {
  switch (status.code()) {
    case absl::StatusCode::kOk: return kExitOk;
    case absl::StatusCode::kInvalidArgument:
    case absl::StatusCode::kNotFound:
    case absl::StatusCode::kResourceExhausted:
    case absl::StatusCode::kFailedPrecondition:
    case absl::StatusCode::kUnimplemented:
    case absl::StatusCode::kOutOfRange:
    case absl::StatusCode::kAlreadyExists:
      return kExitBadInput;
    default: return kExitRuntimeFailure;
  }
}

inline int Fail(const absl::Status& status) {
  std::cerr << "sm4depth: " << status.message() << "\n";
  return ExitCodeFor(status);
}

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_EXIT_CODES_H_
