#include "sm4depth/atomic_file.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstdio>
#include <climits>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iterator>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"

namespace sm4depth {

absl::Status WriteError(const std::string& path, int err) {
  switch (err) {
    case 0:
      return absl::UnavailableError(absl::StrCat("cannot write ", path, ": the write failed"));
    case ENOSPC:
    case EDQUOT:
    case EFBIG:
    case EIO:
    case ENOMEM:
      return absl::UnavailableError(
          absl::StrCat("cannot write ", path, ": ", std::strerror(err)));
    default:
      return absl::InvalidArgumentError(
          absl::StrCat("cannot write ", path, ": ", std::strerror(err)));
  }
}

namespace {

absl::Status CannotWrite(const std::string& path, int err) { return WriteError(path, err); }

// Where the bytes for `path` land. A symbolic link is followed: the file it names is replaced
// and the link stays. A path that names something other than a regular file (/dev/stdout, a
// terminal, a FIFO, /dev/null) is written in place. Trap: renaming a temporary over such a path
// replaced the device or the link itself with a regular file, so `--json /dev/stdout` printed
// nothing and, as root, left a plain file where /dev/stdout was. Paths under /dev/ and /proc/
// are always written in place (also /dev/stdout redirected to a regular file: replacing that
// file would send the program's later output to the unlinked old one).
struct Target {
  std::string file;  // the file to replace, or the path to write in place
  bool in_place = false;
  int error = 0;  // errno when the path cannot be a file at all (a directory)
};

Target ResolveTarget(const std::string& path) {
  Target t{path, false, 0};
  if (absl::StartsWith(path, "/dev/") || absl::StartsWith(path, "/proc/")) {
    t.in_place = true;
    return t;
  }
  struct stat ls;
  if (::lstat(path.c_str(), &ls) != 0) return t;  // a new file
  struct stat st;
  if (::stat(path.c_str(), &st) != 0) {
    // A dangling link: the file it names is created.
    if (S_ISLNK(ls.st_mode)) {
      std::string link(4096, '\0');
      const ssize_t n = ::readlink(path.c_str(), link.data(), link.size());
      if (n > 0) {
        link.resize(static_cast<size_t>(n));
        const size_t slash = path.rfind('/');
        t.file = link[0] == '/' || slash == std::string::npos
                     ? link
                     : absl::StrCat(path.substr(0, slash + 1), link);
      }
    }
    return t;
  }
  if (S_ISDIR(st.st_mode)) {
    t.error = EISDIR;
  } else if (!S_ISREG(st.st_mode)) {
    t.in_place = true;
  } else if (S_ISLNK(ls.st_mode)) {
    char resolved[PATH_MAX];
    if (::realpath(path.c_str(), resolved) != nullptr) t.file = resolved;
  }
  return t;
}

std::string TemporaryBeside(const std::string& path) {
  const size_t slash = path.rfind('/');
  const std::string dir = slash == std::string::npos ? "" : path.substr(0, slash + 1);
  const std::string name = slash == std::string::npos ? path : path.substr(slash + 1);
  const size_t dot = name.rfind('.');
  const std::string stem = dot == std::string::npos || dot == 0 ? name : name.substr(0, dot);
  const std::string ext = dot == std::string::npos || dot == 0 ? "" : name.substr(dot);
  return absl::StrCat(dir, ".", stem, ".partial-", ::getpid(), ext);
}

// Writes all of bytes to fd (EINTR: Ctrl-C arrives while files are being written).
bool WriteAll(int fd, absl::string_view bytes) {
  size_t done = 0;
  while (done < bytes.size()) {
    const ssize_t n = ::write(fd, bytes.data() + done, bytes.size() - done);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) return false;
    done += static_cast<size_t>(n);
  }
  return true;
}

absl::Status WriteInPlace(const std::string& path, absl::string_view bytes) {
  const int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) return CannotWrite(path, errno);
  const bool ok = WriteAll(fd, bytes);
  const int err = errno;
  if (::close(fd) != 0 && ok) return CannotWrite(path, errno);
  if (!ok) return CannotWrite(path, err);
  return absl::OkStatus();
}

}  // namespace

std::string TemporaryPathFor(const std::string& path) {
  const Target t = ResolveTarget(path);
  if (!t.in_place) return TemporaryBeside(t.file);
  // Beside a device there is no place for it: the temporary directory, the extension kept.
  const char* tmpdir = std::getenv("TMPDIR");
  const std::string dir = tmpdir != nullptr && *tmpdir != '\0' ? tmpdir : "/tmp";
  const size_t slash = path.rfind('/');
  return TemporaryBeside(
      absl::StrCat(dir, "/", slash == std::string::npos ? path : path.substr(slash + 1)));
}

absl::Status CommitTemporary(const std::string& temporary, const std::string& path) {
  const Target t = ResolveTarget(path);
  if (t.error != 0) {
    std::remove(temporary.c_str());
    return CannotWrite(path, t.error);
  }
  if (t.in_place) {
    std::ifstream in(temporary, std::ios::binary);
    std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    const bool read = static_cast<bool>(in) || in.eof();
    std::remove(temporary.c_str());
    if (!read) return CannotWrite(temporary, EIO);
    return WriteInPlace(path, bytes);
  }
  if (std::rename(temporary.c_str(), t.file.c_str()) != 0) {
    const int err = errno;
    std::remove(temporary.c_str());
    return CannotWrite(path, err);
  }
  return absl::OkStatus();
}

absl::Status CheckWritable(const std::string& path) {
  const Target t = ResolveTarget(path);
  if (t.error != 0) return CannotWrite(path, t.error);
  if (t.in_place) {
    if (::access(path.c_str(), F_OK) == 0) {
      return ::access(path.c_str(), W_OK) == 0 ? absl::OkStatus() : CannotWrite(path, errno);
    }
    // A new file under /dev/ or /proc/: whether it can be created.
    const int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0644);
    if (fd < 0) return CannotWrite(path, errno);
    ::close(fd);
    std::remove(path.c_str());
    return absl::OkStatus();
  }
  const std::string tmp = TemporaryBeside(t.file);
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0644);
  if (fd < 0) return CannotWrite(path, errno);
  ::close(fd);
  std::remove(tmp.c_str());
  return absl::OkStatus();
}

absl::Status WriteFileAtomically(const std::string& path, absl::string_view bytes) {
  const Target t = ResolveTarget(path);
  if (t.error != 0) return CannotWrite(path, t.error);
  if (t.in_place) return WriteInPlace(path, bytes);
  const std::string tmp = TemporaryBeside(t.file);
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) return CannotWrite(path, errno);
  if (!WriteAll(fd, bytes)) {
    const int err = errno;
    ::close(fd);
    std::remove(tmp.c_str());
    return CannotWrite(path, err);
  }
  if (::close(fd) != 0) {
    const int err = errno;
    std::remove(tmp.c_str());
    return CannotWrite(path, err);
  }
  return CommitTemporary(tmp, path);
}

absl::Status MakeDirectories(const std::string& path) {
  if (path.empty()) return absl::OkStatus();
  std::string partial;
  for (size_t i = 0; i <= path.size(); ++i) {
    if (i == path.size() || (path[i] == '/' && i > 0)) {
      partial = path.substr(0, i);
      if (::mkdir(partial.c_str(), 0755) != 0 && errno != EEXIST) {
        const int err = errno;
        const std::string what = absl::StrCat("cannot create directory ", partial, ": ",
                                              std::strerror(err));
        // A full disk is a failure while running, as for WriteError.
        return err == ENOSPC || err == EDQUOT || err == EIO ? absl::UnavailableError(what)
                                                              : absl::InvalidArgumentError(what);
      }
    }
  }
  struct stat st;
  if (::stat(path.c_str(), &st) != 0 || !S_ISDIR(st.st_mode)) {
    return absl::InvalidArgumentError(absl::StrCat(path, " exists and is not a directory"));
  }
  return absl::OkStatus();
}

}  // namespace sm4depth
