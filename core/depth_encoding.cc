#include "sm4depth/depth_encoding.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <fstream>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "sm4depth/atomic_file.h"

namespace sm4depth {

const char* DepthEncodingName(DepthEncoding e) {
  switch (e) {
    case DepthEncoding::kFloat32: return "FLOAT32";
    case DepthEncoding::kFloat16: return "FLOAT16";
    case DepthEncoding::kUint16Mm: return "UINT16_MM";
  }
  return "?";
}

int DepthEncodingBytesPerPixel(DepthEncoding e) { return e == DepthEncoding::kFloat32 ? 4 : 2; }

namespace {

uint16_t ToMillimetres(float d) {
  if (!(d > 0)) return 0;  // invalid, negative and NaN alike
  const double mm = std::round(static_cast<double>(d) * 1000.0);
  return static_cast<uint16_t>(std::min(mm, 65535.0));
}

// The x256 PNG convention keeps 0 for invalid; a valid depth never rounds to 0.
uint16_t ToPng256(float d) {
  if (!(d > 0)) return 0;
  const double v = std::round(static_cast<double>(d) * 256.0);
  return static_cast<uint16_t>(std::clamp(v, 1.0, 65535.0));
}

cv::Mat Continuous32F(const cv::Mat& m) {
  CV_Assert(m.type() == CV_32F);
  return m.isContinuous() ? m : m.clone();
}

}  // namespace

std::string EncodeDepth(const cv::Mat& depth_m, DepthEncoding encoding) {
  cv::Mat d = Continuous32F(depth_m);
  const size_t n = d.total();
  std::string out(n * DepthEncodingBytesPerPixel(encoding), '\0');
  // x86 and ARM Linux are little-endian: the in-memory layout is the wire layout.
  static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__, "little-endian host assumed");
  switch (encoding) {
    case DepthEncoding::kFloat32:
      std::memcpy(out.data(), d.data, out.size());
      break;
    case DepthEncoding::kFloat16: {
      cv::Mat half(d.rows, d.cols, CV_16F, out.data());
      d.convertTo(half, CV_16F);
      break;
    }
    case DepthEncoding::kUint16Mm: {
      const float* src = d.ptr<float>();
      auto* dst = reinterpret_cast<uint16_t*>(out.data());
      for (size_t i = 0; i < n; ++i) dst[i] = ToMillimetres(src[i]);
      break;
    }
  }
  return out;
}

absl::StatusOr<cv::Mat> DecodeDepth(absl::string_view bytes, int width, int height,
                                    DepthEncoding encoding) {
  const size_t n = static_cast<size_t>(width) * height;
  if (width <= 0 || height <= 0 || bytes.size() != n * DepthEncodingBytesPerPixel(encoding)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "depth data of ", bytes.size(), " bytes does not fit ", width, "x", height, " ",
        DepthEncodingName(encoding)));
  }
  cv::Mat out(height, width, CV_32F);
  switch (encoding) {
    case DepthEncoding::kFloat32:
      std::memcpy(out.data, bytes.data(), bytes.size());
      break;
    case DepthEncoding::kFloat16: {
      cv::Mat half(height, width, CV_16F, const_cast<char*>(bytes.data()));
      half.convertTo(out, CV_32F);
      break;
    }
    case DepthEncoding::kUint16Mm: {
      const auto* src = reinterpret_cast<const uint16_t*>(bytes.data());
      float* dst = out.ptr<float>();
      for (size_t i = 0; i < n; ++i) dst[i] = src[i] * 0.001f;
      break;
    }
  }
  return out;
}

namespace {

std::string Extension(absl::string_view path) {
  size_t dot = path.rfind('.');
  if (dot == absl::string_view::npos) return "";
  return absl::AsciiStrToLower(path.substr(dot));
}

void PutU32(std::string* s, uint32_t v) {
  for (int k = 0; k < 4; ++k) s->push_back(static_cast<char>(v >> (8 * k)));
}
void PutU64(std::string* s, uint64_t v) {
  for (int k = 0; k < 8; ++k) s->push_back(static_cast<char>(v >> (8 * k)));
}
void PutF32(std::string* s, float f) {
  uint32_t v;
  std::memcpy(&v, &f, 4);
  PutU32(s, v);
}
void PutAttribute(std::string* s, const char* name, const char* type, const std::string& value) {
  s->append(name);
  s->push_back('\0');
  s->append(type);
  s->push_back('\0');
  PutU32(s, static_cast<uint32_t>(value.size()));
  s->append(value);
}

// OpenEXR 2, single part, scanline, no compression, one FLOAT channel "Y".
std::string EncodeExr(const cv::Mat& d) {
  const int w = d.cols, h = d.rows;
  std::string out;
  PutU32(&out, 20000630);  // magic
  PutU32(&out, 2);         // version 2, flags 0
  std::string channels = "Y";
  channels.push_back('\0');
  PutU32(&channels, 2);                           // FLOAT
  channels.append(std::string("\0\0\0\0", 4));    // pLinear + reserved
  PutU32(&channels, 1);                           // x sampling
  PutU32(&channels, 1);                           // y sampling
  channels.push_back('\0');
  PutAttribute(&out, "channels", "chlist", channels);
  PutAttribute(&out, "compression", "compression", std::string(1, '\0'));
  std::string box;
  PutU32(&box, 0);
  PutU32(&box, 0);
  PutU32(&box, static_cast<uint32_t>(w - 1));
  PutU32(&box, static_cast<uint32_t>(h - 1));
  PutAttribute(&out, "dataWindow", "box2i", box);
  PutAttribute(&out, "displayWindow", "box2i", box);
  PutAttribute(&out, "lineOrder", "lineOrder", std::string(1, '\0'));
  std::string one;
  PutF32(&one, 1.0f);
  PutAttribute(&out, "pixelAspectRatio", "float", one);
  std::string center;
  PutF32(&center, 0.0f);
  PutF32(&center, 0.0f);
  PutAttribute(&out, "screenWindowCenter", "v2f", center);
  PutAttribute(&out, "screenWindowWidth", "float", one);
  out.push_back('\0');  // end of header
  const uint64_t line_bytes = 8 + 4 * static_cast<uint64_t>(w);
  const uint64_t first = out.size() + 8 * static_cast<uint64_t>(h);
  for (int y = 0; y < h; ++y) PutU64(&out, first + y * line_bytes);
  for (int y = 0; y < h; ++y) {
    PutU32(&out, static_cast<uint32_t>(y));
    PutU32(&out, static_cast<uint32_t>(4 * w));
    out.append(reinterpret_cast<const char*>(d.ptr<float>(y)), 4 * static_cast<size_t>(w));
  }
  return out;
}

// Reads single-part scanline EXRs with one uncompressed FLOAT channel, as EncodeExr writes.
absl::StatusOr<cv::Mat> DecodeOwnExr(const std::string& path, const std::string& bytes) {
  auto bad = [&](const char* why) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": unsupported EXR (", why, ")"));
  };
  auto u32 = [&](size_t at) {
    uint32_t v;
    std::memcpy(&v, bytes.data() + at, 4);
    return v;
  };
  if (bytes.size() < 8 || u32(0) != 20000630) return bad("not an OpenEXR file");
  if ((u32(4) & 0xff) != 2 || (u32(4) >> 8) != 0) return bad("not a single-part scanline file");
  size_t p = 8;
  int32_t win[4] = {0, 0, -1, -1};
  bool float_channel = false, uncompressed = false;
  while (true) {
    size_t name_end = bytes.find('\0', p);
    if (name_end == std::string::npos) return bad("truncated header");
    std::string name = bytes.substr(p, name_end - p);
    p = name_end + 1;
    if (name.empty()) break;
    size_t type_end = bytes.find('\0', p);
    if (type_end == std::string::npos || type_end + 5 > bytes.size()) return bad("truncated header");
    std::string type = bytes.substr(p, type_end - p);
    const uint32_t size = u32(type_end + 1);
    p = type_end + 5;
    if (p + size > bytes.size()) return bad("truncated header");
    if (name == "channels") {
      // one channel: name\0, pixel type, pLinear+reserved, sampling x, y; then \0
      size_t ch_end = bytes.find('\0', p);
      if (ch_end == std::string::npos || ch_end + 17 + 1 != p + size) return bad("not one channel");
      float_channel = u32(ch_end + 1) == 2;
    } else if (name == "compression") {
      uncompressed = size == 1 && bytes[p] == 0;
    } else if (name == "dataWindow" && size == 16) {
      std::memcpy(win, bytes.data() + p, 16);
    }
    p += size;
  }
  if (!float_channel) return bad("channel is not FLOAT");
  if (!uncompressed) return bad("compressed");
  const int64_t w = int64_t{win[2]} - win[0] + 1, h = int64_t{win[3]} - win[1] + 1;
  if (w <= 0 || h <= 0 || w * h > (int64_t{1} << 28)) return bad("bad data window");
  p += 8 * static_cast<size_t>(h);  // offset table; chunks follow in order
  cv::Mat out(static_cast<int>(h), static_cast<int>(w), CV_32F);
  for (int y = 0; y < h; ++y) {
    if (p + 8 + 4 * static_cast<size_t>(w) > bytes.size()) return bad("truncated pixel data");
    if (u32(p + 4) != 4 * w) return bad("unexpected scanline size");
    std::memcpy(out.ptr<float>(y), bytes.data() + p + 8, 4 * static_cast<size_t>(w));
    p += 8 + 4 * static_cast<size_t>(w);
  }
  return out;
}

}  // namespace

bool IsDepthFileExtension(absl::string_view path) {
  std::string ext = Extension(path);
  return ext == ".pfm" || ext == ".png" || ext == ".exr";
}

const char* DepthFileExtension(DepthFileFormat f) {
  switch (f) {
    case DepthFileFormat::kPfm: return ".pfm";
    case DepthFileFormat::kPng256:
    case DepthFileFormat::kPngMm: return ".png";
    case DepthFileFormat::kExr: return ".exr";
  }
  return "";
}

absl::StatusOr<std::string> EncodeDepthFile(const cv::Mat& depth_m, DepthFileFormat format) {
  if (depth_m.empty() || depth_m.type() != CV_32F) {
    return absl::InvalidArgumentError("depth map must be a non-empty CV_32F matrix");
  }
  try {
    std::vector<uchar> bytes;
    switch (format) {
      case DepthFileFormat::kExr: return EncodeExr(Continuous32F(depth_m));
      case DepthFileFormat::kPfm:
        if (!cv::imencode(".pfm", depth_m, bytes)) break;
        return std::string(bytes.begin(), bytes.end());
      case DepthFileFormat::kPng256:
      case DepthFileFormat::kPngMm: {
        const bool mm = format == DepthFileFormat::kPngMm;
        cv::Mat png(depth_m.rows, depth_m.cols, CV_16U);
        for (int y = 0; y < depth_m.rows; ++y) {
          const float* s = depth_m.ptr<float>(y);
          uint16_t* d = png.ptr<uint16_t>(y);
          for (int x = 0; x < depth_m.cols; ++x) d[x] = mm ? ToMillimetres(s[x]) : ToPng256(s[x]);
        }
        if (!cv::imencode(".png", png, bytes)) break;
        return std::string(bytes.begin(), bytes.end());
      }
    }
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("depth file encoding failed: ", e.what()));
  }
  return absl::InternalError("depth file encoding failed");
}

absl::Status WriteDepthFile(const std::string& path, const cv::Mat& depth_m,
                            DepthFileFormat format) {
  auto bytes = EncodeDepthFile(depth_m, format);
  if (!bytes.ok()) {
    return absl::Status(bytes.status().code(),
                        absl::StrCat("cannot write ", path, ": ", bytes.status().message()));
  }
  return WriteFileAtomically(path, *bytes);
}

absl::Status WriteDepthFile(const std::string& path, const cv::Mat& depth_m) {
  const std::string ext = Extension(path);
  if (ext == ".pfm") return WriteDepthFile(path, depth_m, DepthFileFormat::kPfm);
  if (ext == ".png") return WriteDepthFile(path, depth_m, DepthFileFormat::kPng256);
  if (ext == ".exr") return WriteDepthFile(path, depth_m, DepthFileFormat::kExr);
  return absl::InvalidArgumentError(absl::StrCat(
      "unsupported depth file extension for ", path, " (use .pfm, .png or .exr)"));
}

absl::StatusOr<cv::Mat> ReadDepthFile(const std::string& path) {
  const std::string ext = Extension(path);
  if (ext == ".exr") {
    std::ifstream f(path, std::ios::binary);
    if (!f) return absl::NotFoundError(absl::StrCat("cannot read ", path));
    std::string bytes((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
    return DecodeOwnExr(path, bytes);
  }
  cv::Mat m = cv::imread(path, cv::IMREAD_UNCHANGED);
  if (m.empty()) return absl::NotFoundError(absl::StrCat("cannot read ", path));
  if (ext == ".png" && m.type() == CV_16U) {
    cv::Mat out;
    m.convertTo(out, CV_32F, 1.0 / 256.0);
    return out;
  }
  if (m.type() == CV_32F) return m;
  return absl::InvalidArgumentError(absl::StrCat(path, " is not a depth file of this tool"));
}

DepthSummary SummarizeDepth(const cv::Mat& depth_m) {
  DepthSummary s;
  if (depth_m.empty() || depth_m.type() != CV_32F) return s;
  std::vector<float> v;
  v.reserve(depth_m.total());
  for (int y = 0; y < depth_m.rows; ++y) {
    const float* r = depth_m.ptr<float>(y);
    for (int x = 0; x < depth_m.cols; ++x) {
      if (r[x] > 0 && std::isfinite(r[x])) v.push_back(r[x]);
    }
  }
  s.valid_pixels = static_cast<int64_t>(v.size());
  if (v.empty()) return s;
  const auto [lo, hi] = std::minmax_element(v.begin(), v.end());
  s.min_m = *lo;
  s.max_m = *hi;
  std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
  s.median_m = v[v.size() / 2];
  return s;
}

cv::Mat ColorizeDepth(const cv::Mat& depth_m, double min_m, double max_m) {
  const double inv_near = 1.0 / std::max(min_m, 1e-6);
  const double inv_far = 1.0 / std::max(max_m, min_m + 1e-6);
  cv::Mat level(depth_m.rows, depth_m.cols, CV_8U);
  cv::Mat valid(depth_m.rows, depth_m.cols, CV_8U);
  for (int y = 0; y < depth_m.rows; ++y) {
    const float* s = depth_m.ptr<float>(y);
    uint8_t* l = level.ptr<uint8_t>(y);
    uint8_t* v = valid.ptr<uint8_t>(y);
    for (int x = 0; x < depth_m.cols; ++x) {
      const bool ok = s[x] > 0 && std::isfinite(s[x]);
      v[x] = ok ? 255 : 0;
      const double t = ok ? (1.0 / s[x] - inv_far) / (inv_near - inv_far) : 0.0;
      l[x] = static_cast<uint8_t>(std::lround(255.0 * std::clamp(t, 0.0, 1.0)));
    }
  }
  cv::Mat color;
  cv::applyColorMap(level, color, cv::COLORMAP_TURBO);
  color.setTo(cv::Scalar(0, 0, 0), valid == 0);
  return color;
}

}  // namespace sm4depth
