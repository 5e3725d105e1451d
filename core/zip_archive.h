// A reader for the uncompressed ("stored") zip archives that torch.save writes, over a memory
// mapping. Supports ZIP64. Compressed or encrypted entries are refused with a message; every
// offset and size is checked against the mapping before it is used.
//
// Why hand-written: torch.save stores its entries uncompressed so that tensors can be used in
// place, and this reader hands out views into the memory mapping; the zip libraries Debian
// ships (libzip, minizip) copy an entry out through zip_fread/unzReadCurrentFile (for base07,
// about 514 MB copied where views need nothing). It reads only what it must (central
// directory, ZIP64 records, local headers, stored entries) and refuses everything else.
#ifndef SM4DEPTH_CORE_ZIP_ARCHIVE_H_
#define SM4DEPTH_CORE_ZIP_ARCHIVE_H_

#include <cstdint>
#include <map>
#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "mapped_file.h"

namespace sm4depth {

class ZipArchive {
 public:
  struct Entry {
    uint64_t data_offset = 0;  // of the entry's bytes within the file
    uint64_t size = 0;
    uint16_t method = 0;
  };

  static absl::StatusOr<ZipArchive> Open(std::shared_ptr<const MappedFile> file);

  const std::map<std::string, Entry>& entries() const { return entries_; }
  bool Contains(const std::string& name) const { return entries_.count(name) > 0; }
  // The bytes of a stored entry, as a view into the mapping.
  absl::StatusOr<absl::string_view> Read(const std::string& name) const;
  const std::shared_ptr<const MappedFile>& file() const { return file_; }

 private:
  std::shared_ptr<const MappedFile> file_;
  std::map<std::string, Entry> entries_;
};

// True when the bytes start like a zip archive (a local file header).
bool LooksLikeZip(absl::string_view bytes);

}  // namespace sm4depth

#endif  // SM4DEPTH_CORE_ZIP_ARCHIVE_H_
