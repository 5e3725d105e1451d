// A read-only memory mapping of a whole file. Weight files are mapped, never read into a
// buffer: tensors are views into the mapping (kept alive by a shared_ptr) until they are copied
// into the network's parameters.
#ifndef SM4DEPTH_CORE_MAPPED_FILE_H_
#define SM4DEPTH_CORE_MAPPED_FILE_H_

#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace sm4depth {

class MappedFile {
 public:
  static absl::StatusOr<std::shared_ptr<const MappedFile>> Open(const std::string& path);
  ~MappedFile();
  MappedFile(const MappedFile&) = delete;
  MappedFile& operator=(const MappedFile&) = delete;

  const uint8_t* data() const { return data_; }
  size_t size() const { return size_; }
  absl::string_view view() const {
    return absl::string_view(reinterpret_cast<const char*>(data_), size_);
  }
  const std::string& path() const { return path_; }

 private:
  MappedFile() = default;
  const uint8_t* data_ = nullptr;
  size_t size_ = 0;
  std::string path_;
};

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_MAPPED_FILE_H_
