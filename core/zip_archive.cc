#include "zip_archive.h"

#include <cstring>
#include <vector>

#include "absl/strings/str_cat.h"

namespace sm4depth {
namespace {

constexpr uint32_t kLocalHeaderSig = 0x04034b50;
constexpr uint32_t kCentralDirSig = 0x02014b50;
constexpr uint32_t kEndOfCentralDirSig = 0x06054b50;
constexpr uint32_t kZip64EndSig = 0x06064b50;
constexpr uint32_t kZip64LocatorSig = 0x07064b50;

uint16_t U16(const uint8_t* p) { return static_cast<uint16_t>(p[0] | (p[1] << 8)); }
uint32_t U32(const uint8_t* p) {
  return static_cast<uint32_t>(p[0]) | (static_cast<uint32_t>(p[1]) << 8) |
         (static_cast<uint32_t>(p[2]) << 16) | (static_cast<uint32_t>(p[3]) << 24);
}
uint64_t U64(const uint8_t* p) { return U32(p) | (static_cast<uint64_t>(U32(p + 4)) << 32); }

}  // namespace

bool LooksLikeZip(absl::string_view bytes) {
  return bytes.size() >= 4 && U32(reinterpret_cast<const uint8_t*>(bytes.data())) ==
                                  kLocalHeaderSig;
}

absl::StatusOr<ZipArchive> ZipArchive::Open(std::shared_ptr<const MappedFile> file) {
  const uint8_t* d = file->data();
  const uint64_t n = file->size();
  const std::string& path = file->path();
  auto corrupt = [&](const std::string& what) {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": corrupt or truncated zip archive (", what, ")"));
  };
  if (n < 22) return corrupt("too short to hold an end-of-central-directory record");

  // The end-of-central-directory record is within the last 64 KiB + 22 bytes.
  int64_t eocd = -1;
  uint64_t lowest = n > 65557 ? n - 65557 : 0;
  for (uint64_t i = n - 22 + 1; i-- > lowest;) {
    if (U32(d + i) == kEndOfCentralDirSig) {
      eocd = static_cast<int64_t>(i);
      break;
    }
  }
  if (eocd < 0) return corrupt("no end-of-central-directory record");
  const uint8_t* e = d + eocd;
  uint64_t count = U16(e + 10);
  uint64_t cd_size = U32(e + 12);
  uint64_t cd_offset = U32(e + 16);
  if (count == 0xFFFF || cd_size == 0xFFFFFFFFu || cd_offset == 0xFFFFFFFFu) {
    if (eocd < 20 || U32(d + eocd - 20) != kZip64LocatorSig) {
      return corrupt("ZIP64 locator missing");
    }
    uint64_t z64 = U64(d + eocd - 20 + 8);
    // TRAP: offsets read from the file are 64-bit; "z64 + 56 > n" wraps for z64 near 2^64 and
    // lets U32(d + z64) read before the mapping (found by fuzz/zip_fuzzer). Compare against
    // n - z64 instead, after z64 <= n.
    if (z64 > n || n - z64 < 56 || U32(d + z64) != kZip64EndSig) {
      return corrupt("bad ZIP64 record");
    }
    count = U64(d + z64 + 32);
    cd_size = U64(d + z64 + 40);
    cd_offset = U64(d + z64 + 48);
  }
  if (cd_offset > n || cd_size > n - cd_offset) return corrupt("central directory out of range");
  // Each central directory header is at least 46 bytes: bounds the claimed count.
  if (count > cd_size / 46) return corrupt("entry count larger than the central directory");

  ZipArchive archive;
  archive.file_ = file;
  uint64_t p = cd_offset;
  const uint64_t cd_end = cd_offset + cd_size;
  for (uint64_t i = 0; i < count; ++i) {
    if (p + 46 > cd_end || U32(d + p) != kCentralDirSig) return corrupt("bad central directory");
    const uint8_t* h = d + p;
    uint16_t flags = U16(h + 8);
    uint16_t method = U16(h + 10);
    uint64_t csize = U32(h + 20);
    uint64_t usize = U32(h + 24);
    uint16_t name_len = U16(h + 28);
    uint16_t extra_len = U16(h + 30);
    uint16_t comment_len = U16(h + 32);
    uint64_t local = U32(h + 42);
    if (p + 46 + name_len + extra_len + comment_len > cd_end) return corrupt("bad entry header");
    std::string name(reinterpret_cast<const char*>(h + 46), name_len);
    // ZIP64 extended information: only the fields whose 32-bit value is saturated are present.
    const uint8_t* x = h + 46 + name_len;
    const uint8_t* x_end = x + extra_len;
    while (x + 4 <= x_end) {
      uint16_t id = U16(x);
      uint16_t len = U16(x + 2);
      const uint8_t* f = x + 4;
      if (f + len > x_end) return corrupt("bad extra field");
      if (id == 0x0001) {
        const uint8_t* q = f;
        auto take = [&](uint64_t* v) {
          if (q + 8 <= f + len) {
            *v = U64(q);
            q += 8;
          }
        };
        if (usize == 0xFFFFFFFFu) take(&usize);
        if (csize == 0xFFFFFFFFu) take(&csize);
        if (local == 0xFFFFFFFFu) take(&local);
      }
      x = f + len;
    }
    if (flags & 1) {
      return absl::InvalidArgumentError(absl::StrCat(path, ": entry ", name, " is encrypted"));
    }
    // The same trap as the ZIP64 record's offset above: `local` may come from a ZIP64 extra
    // field, so "local + 30 > n" can wrap (found by fuzz/zip_fuzzer).
    if (local > n || n - local < 30 || U32(d + local) != kLocalHeaderSig) {
      return corrupt(absl::StrCat("bad local header for ", name));
    }
    uint64_t data = local + 30 + U16(d + local + 26) + U16(d + local + 28);
    if (data > n || csize > n - data) {
      return corrupt(absl::StrCat("entry ", name, " extends past the end of the file"));
    }
    Entry entry;
    entry.data_offset = data;
    entry.size = method == 0 ? usize : csize;
    entry.method = method;
    if (method == 0 && csize != usize) return corrupt(absl::StrCat("entry ", name, " sizes"));
    archive.entries_[name] = entry;
    p += 46 + name_len + extra_len + comment_len;
  }
  return archive;
}

absl::StatusOr<absl::string_view> ZipArchive::Read(const std::string& name) const {
  auto it = entries_.find(name);
  if (it == entries_.end()) {
    return absl::InvalidArgumentError(
        absl::StrCat(file_->path(), ": archive has no entry ", name));
  }
  if (it->second.method != 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        file_->path(), ": entry ", name, " is compressed (zip method ", it->second.method,
        "); torch.save writes uncompressed entries, re-save the checkpoint with torch.save"));
  }
  return absl::string_view(reinterpret_cast<const char*>(file_->data() + it->second.data_offset),
                           it->second.size);
}

}  // namespace sm4depth
