// Files that appear whole or not at all: written to a temporary beside the target, then renamed
// over it. An interrupted or crashed run leaves no half-written output under the final name.
#ifndef SM4DEPTH_ATOMIC_FILE_H_
#define SM4DEPTH_ATOMIC_FILE_H_

#include <string>

#include "absl/status/status.h"
#include "absl/strings/string_view.h"

namespace sm4depth {

// A temporary name in the same directory that keeps the extension (so writers that choose the
// format by extension, like cv::imwrite, still work): DIR/.NAME.partial-PID.EXT
std::string TemporaryPathFor(const std::string& path);

// Writes bytes to TemporaryPathFor(path) and renames it to path. Errors name the path.
absl::Status WriteFileAtomically(const std::string& path, absl::string_view bytes);

// Renames a finished temporary over the target (errors name both).
absl::Status CommitTemporary(const std::string& temporary, const std::string& path);

// Whether path could be written, tried by creating and removing its temporary: before a
// long run whose result would have nowhere to go. The error is WriteFileAtomically's.
absl::Status CheckWritable(const std::string& path);

// The error for a file that could not be written, "cannot write PATH: <strerror>". A full disk,
// a quota, a file size limit or an I/O error (ENOSPC, EDQUOT, EFBIG, EIO, ENOMEM) is a failure
// while running: Unavailable (exit 1). Anything about the path itself (a missing directory, no
// permission, a directory in the way, a read-only file system) is a bad argument:
// InvalidArgument (exit 2). err 0 (a stream that failed without saying why) counts as running.
absl::Status WriteError(const std::string& path, int err);

// Creates a directory and its parents (like mkdir -p); OK if it exists.
absl::Status MakeDirectories(const std::string& path);

}  // namespace sm4depth

#endif  // SM4DEPTH_ATOMIC_FILE_H_
