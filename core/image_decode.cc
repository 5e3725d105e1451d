#include "sm4depth/image_decode.h"

#include <zlib.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <string>
#include <vector>

#include <opencv2/imgcodecs.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/escaping.h"
#include "sm4depth/readable_file.h"

namespace sm4depth {
namespace {

constexpr unsigned char kPngMagic[8] = {0x89, 'P', 'N', 'G', 0x0d, 0x0a, 0x1a, 0x0a};

uint32_t Be32(const unsigned char* p) {
  return (uint32_t{p[0]} << 24) | (uint32_t{p[1]} << 16) | (uint32_t{p[2]} << 8) | p[3];
}
uint16_t Be16(const unsigned char* p) { return static_cast<uint16_t>((p[0] << 8) | p[1]); }

absl::StatusOr<ImageHeader> ReadPngHeader(absl::string_view bytes) {
  const auto* d = reinterpret_cast<const unsigned char*>(bytes.data());
  // signature, then the IHDR chunk: length 13, "IHDR", width, height, ...
  if (bytes.size() < 8 + 8 + 13 + 4 || Be32(d + 8) != 13 || std::memcmp(d + 12, "IHDR", 4) != 0) {
    return absl::InvalidArgumentError("corrupt or truncated PNG: no IHDR chunk");
  }
  ImageHeader h;
  h.codec = ImageCodec::kPng;
  uint32_t w = Be32(d + 16), ht = Be32(d + 20);
  if (w == 0 || ht == 0 || w > 0x7fffffffu || ht > 0x7fffffffu) {
    return absl::InvalidArgumentError(absl::StrCat("corrupt PNG: IHDR size ", w, "x", ht));
  }
  h.width = static_cast<int>(w);
  h.height = static_cast<int>(ht);
  return h;
}

bool IsJpegSof(unsigned char m) {
  return (m >= 0xC0 && m <= 0xCF) && m != 0xC4 && m != 0xC8 && m != 0xCC;
}

absl::StatusOr<ImageHeader> ReadJpegHeader(absl::string_view bytes) {
  const auto* d = reinterpret_cast<const unsigned char*>(bytes.data());
  const size_t n = bytes.size();
  size_t p = 2;  // after SOI
  while (p + 4 <= n) {
    if (d[p] != 0xFF) return absl::InvalidArgumentError("corrupt JPEG: bad marker in the header");
    unsigned char m = d[p + 1];
    if (m == 0xFF) {  // fill byte
      ++p;
      continue;
    }
    if (m == 0x01 || (m >= 0xD0 && m <= 0xD7)) {  // markers without a length
      p += 2;
      continue;
    }
    if (m == 0xD9 || m == 0xDA) {
      return absl::InvalidArgumentError("corrupt JPEG: image data before the frame header");
    }
    const size_t len = Be16(d + p + 2);
    if (len < 2) return absl::InvalidArgumentError("corrupt JPEG: bad segment length");
    if (IsJpegSof(m)) {
      if (p + 2 + len > n || len < 8) {
        return absl::InvalidArgumentError("corrupt or truncated JPEG: short frame header");
      }
      ImageHeader h;
      h.codec = ImageCodec::kJpeg;
      h.height = Be16(d + p + 5);
      h.width = Be16(d + p + 7);
      if (h.width == 0 || h.height == 0) {
        return absl::InvalidArgumentError(
            absl::StrCat("corrupt JPEG: frame header size ", h.width, "x", h.height));
      }
      return h;
    }
    p += 2 + len;
  }
  return absl::InvalidArgumentError("corrupt or truncated JPEG: no frame header");
}

// Entropy-coded data stuffs every 0xFF, so an FF D9 after the first scan is the end-of-image
// marker. Without one the file was cut short, which libjpeg would only warn about.
bool JpegHasEndMarker(absl::string_view bytes) {
  const auto* d = reinterpret_cast<const unsigned char*>(bytes.data());
  for (size_t i = bytes.size(); i-- > 3;) {
    if (d[i - 1] == 0xFF && d[i] == 0xD9) return true;
  }
  return false;
}

// Every chunk up to IEND whole and with its CRC (bytes after IEND are left alone, as libpng
// leaves them).
// TRAP: libpng reports a damaged chunk through its default error handler, which prints
// "libpng error: IDAT: CRC error" on stderr before OpenCV's imdecode fails: a second line
// beside the CLI's one, and a raw line in the middle of the server's JSON log. Checked here
// first, the damage is this frame's error alone, ancillary chunks included (libpng would only
// warn of those). zlib's crc32 takes about 0.6 ms for a 2.5 MB 1080p PNG.
absl::Status CheckPngChunks(absl::string_view bytes) {
  const auto* d = reinterpret_cast<const unsigned char*>(bytes.data());
  const size_t n = bytes.size();
  size_t p = 8;  // after the signature
  while (p + 12 <= n) {
    const uint32_t len = Be32(d + p);
    const std::string type(reinterpret_cast<const char*>(d + p + 4), 4);
    if (!std::all_of(type.begin(), type.end(), absl::ascii_isalpha) || len > 0x7fffffffu) {
      return absl::InvalidArgumentError(
          absl::StrCat("corrupt PNG: no chunk where one should start (byte ", p, ")"));
    }
    if (len > n - p - 12) break;  // cut short inside this chunk
    const uLong crc = crc32(crc32(0L, Z_NULL, 0), d + p + 4, 4 + len);
    if (crc != Be32(d + p + 8 + len)) {
      return absl::InvalidArgumentError(absl::StrCat(
          "corrupt PNG: its ", type, " chunk (byte ", p, ") fails its CRC check: damaged"));
    }
    if (type == "IEND") return absl::OkStatus();
    p += 12 + len;
  }
  return absl::InvalidArgumentError("truncated PNG: no IEND chunk");
}

}  // namespace

const char* ImageCodecName(ImageCodec c) {
  switch (c) {
    case ImageCodec::kJpeg: return "JPEG";
    case ImageCodec::kPng: return "PNG";
    case ImageCodec::kUnknown: break;
  }
  return "unknown";
}

ImageCodec SniffImageCodec(absl::string_view bytes) {
  if (bytes.size() >= 8 && std::memcmp(bytes.data(), kPngMagic, 8) == 0) return ImageCodec::kPng;
  if (bytes.size() >= 3 && static_cast<unsigned char>(bytes[0]) == 0xFF &&
      static_cast<unsigned char>(bytes[1]) == 0xD8 &&
      static_cast<unsigned char>(bytes[2]) == 0xFF) {
    return ImageCodec::kJpeg;
  }
  return ImageCodec::kUnknown;
}

absl::StatusOr<ImageHeader> ReadImageHeader(absl::string_view bytes) {
  switch (SniffImageCodec(bytes)) {
    case ImageCodec::kPng: return ReadPngHeader(bytes);
    case ImageCodec::kJpeg: return ReadJpegHeader(bytes);
    case ImageCodec::kUnknown: break;
  }
  if (bytes.empty()) return absl::InvalidArgumentError("image is empty (0 bytes)");
  return absl::InvalidArgumentError(absl::StrCat(
      "image is neither JPEG nor PNG (first bytes: ",
      absl::BytesToHexString(bytes.substr(0, 8)), ")"));
}

namespace {

// Writes (check = false) or compares (check = true: whether the row still holds it) the same
// pseudo-random bytes over a row.
bool MarkRow(uint8_t* row, int bytes, bool check) {
  uint32_t x = 0x9e3779b9u;
  for (int i = 0; i < bytes; ++i) {
    x = x * 1664525u + 1013904223u;
    const uint8_t v = static_cast<uint8_t>(x >> 24);
    if (!check) {
      row[i] = v;
    } else if (row[i] != v) {
      return false;
    }
  }
  return true;
}

}  // namespace

absl::StatusOr<cv::Mat> DecodeImage(absl::string_view bytes, int64_t max_pixels, cv::Mat* reuse) {
  auto header = ReadImageHeader(bytes);
  if (!header.ok()) return header.status();
  const int64_t pixels = static_cast<int64_t>(header->width) * header->height;
  if (pixels > max_pixels) {
    return absl::ResourceExhaustedError(absl::StrCat(
        ImageCodecName(header->codec), " header claims ", header->width, "x", header->height,
        " = ", pixels, " pixels, over the ", max_pixels, "-pixel limit"));
  }
  if (header->codec == ImageCodec::kJpeg && !JpegHasEndMarker(bytes)) {
    return absl::InvalidArgumentError("truncated JPEG: no end-of-image marker");
  }
  if (header->codec == ImageCodec::kPng) {
    if (absl::Status st = CheckPngChunks(bytes); !st.ok()) return st;
  }
  // TRAP: imdecode(buf, flags, dst) returns *dst untouched when the decoder cannot read the
  // header (OpenCV's imdecode_ gives up before Mat::create). With a reused buffer that is the
  // previous frame's image, which would be answered as this frame's: a corrupt PNG did exactly
  // that (ServiceTest.EveryBadInputFailsAloneAndTheNextFrameSucceeds). So a buffer of another
  // size is dropped first (a failure then leaves it empty), and a buffer of this size gets a
  // pseudo-random last row that a decode overwrites and no image repeats by chance: still
  // there afterwards means nothing was decoded.
  bool marked = false;
  if (reuse != nullptr && !reuse->empty()) {
    if (reuse->cols != header->width || reuse->rows != header->height ||
        reuse->type() != CV_8UC3) {
      reuse->release();
    } else {
      MarkRow(reuse->ptr<uint8_t>(reuse->rows - 1), reuse->cols * 3, /*check=*/false);
      marked = true;
    }
  }
  cv::Mat image;
  try {
    // imdecode takes a non-const Mat header; it only reads from it. With dst it decodes into
    // dst (Mat::create: the memory stays when size and type match).
    cv::Mat buf(1, static_cast<int>(bytes.size()), CV_8U,
                const_cast<char*>(bytes.data()));
    image = cv::imdecode(buf, cv::IMREAD_COLOR | cv::IMREAD_IGNORE_ORIENTATION, reuse);
  } catch (const cv::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat("corrupt ", ImageCodecName(header->codec),
                                                   ": ", e.what()));
  }
  if (image.empty() ||
      (marked && image.type() == CV_8UC3 && image.rows == header->height &&
       image.cols == header->width &&
       MarkRow(image.ptr<uint8_t>(image.rows - 1), image.cols * 3, /*check=*/true))) {
    return absl::InvalidArgumentError(
        absl::StrCat("corrupt or truncated ", ImageCodecName(header->codec), ": decoding failed"));
  }
  if (image.cols != header->width || image.rows != header->height || image.type() != CV_8UC3) {
    return absl::InvalidArgumentError(absl::StrCat(
        "corrupt ", ImageCodecName(header->codec), ": decoded ", image.cols, "x", image.rows,
        " but the header says ", header->width, "x", header->height));
  }
  return image;
}

absl::StatusOr<cv::Mat> ReadImageFile(const std::string& path, int64_t max_pixels) {
  auto bytes = ReadWholeFile(path, kMaxImageFileBytes, "image");
  if (!bytes.ok()) return bytes.status();
  auto image = DecodeImage(*bytes, max_pixels);
  if (!image.ok()) {
    return absl::Status(image.status().code(), absl::StrCat(path, ": ", image.status().message()));
  }
  return image;
}

}  // namespace sm4depth
