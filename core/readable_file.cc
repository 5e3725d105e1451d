#include "sm4depth/readable_file.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

#include "absl/strings/str_cat.h"

namespace sm4depth {
namespace {

// "cannot read WHAT PATH: WHY" (WHAT left out when empty).
std::string CannotReadMessage(const std::string& path, absl::string_view what,
                              absl::string_view why) {
  return absl::StrCat("cannot read ", what, what.empty() ? "" : " ", path, ": ", why);
}

absl::Status CannotRead(const std::string& path, absl::string_view what, int err) {
  const std::string message = CannotReadMessage(path, what, std::strerror(err));
  return err == ENOENT ? absl::NotFoundError(message) : absl::InvalidArgumentError(message);
}

}  // namespace

absl::Status CheckReadableFile(const std::string& path, absl::string_view what) {
  struct stat st;
  if (::stat(path.c_str(), &st) != 0) return CannotRead(path, what, errno);
  if (S_ISDIR(st.st_mode)) return CannotRead(path, what, EISDIR);
  if (::access(path.c_str(), R_OK) != 0) return CannotRead(path, what, errno);
  return absl::OkStatus();
}

absl::StatusOr<std::string> ReadWholeFile(const std::string& path, int64_t max_bytes,
                                          absl::string_view what) {
  if (absl::Status st = CheckReadableFile(path, what); !st.ok()) return st;
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) return CannotRead(path, what, errno);
  std::string bytes;
  struct stat st;
  if (::fstat(fd, &st) == 0 && S_ISREG(st.st_mode) && st.st_size <= max_bytes) {
    bytes.reserve(static_cast<size_t>(st.st_size));
  }
  char buffer[1 << 16];
  while (true) {
    const ssize_t n = ::read(fd, buffer, sizeof(buffer));
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) {
      const int err = errno;
      ::close(fd);
      return CannotRead(path, what, err);
    }
    if (n == 0) break;
    if (static_cast<int64_t>(bytes.size()) + n > max_bytes) {
      ::close(fd);
      return absl::InvalidArgumentError(
          CannotReadMessage(path, what, absl::StrCat("larger than ", max_bytes, " bytes")));
    }
    bytes.append(buffer, static_cast<size_t>(n));
  }
  ::close(fd);
  return bytes;
}

}  // namespace sm4depth
