// Reading a whole input file, with errors a user can act on.
//
// TRAP: std::ifstream opens a directory without complaint on Linux, and reading it then throws
// std::ios_failure from inside libstdc++ ("basic_filebuf::underflow error reading the file: Is a
// directory") through istreambuf_iterator: `sm4depth image DIR` and `infer --image DIR` were
// aborted by it. Input files are read through these functions, which stat first.
#ifndef SM4DEPTH_READABLE_FILE_H_
#define SM4DEPTH_READABLE_FILE_H_

#include <cstdint>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace sm4depth {

// Whether path names something that can be read as a file: OK for a regular file (and for a
// pipe or device, such as /dev/stdin); otherwise "cannot read WHAT PATH: No such file or
// directory" (NotFound), "...: Is a directory" or "...: Permission denied" (InvalidArgument).
// `what` says what the file was meant to be ("image", "calibration"); empty, it is left out.
absl::Status CheckReadableFile(const std::string& path, absl::string_view what = "");

// The file's bytes, at most max_bytes of them ("cannot read WHAT PATH: larger than N bytes"
// beyond that); the errors of CheckReadableFile, and a read error's own.
absl::StatusOr<std::string> ReadWholeFile(const std::string& path, int64_t max_bytes,
                                          absl::string_view what = "");

}  // namespace sm4depth

#endif  // SM4DEPTH_READABLE_FILE_H_
