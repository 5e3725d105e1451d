#include "sm4depth/depth_encoding.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <Iex.h>
#include <ImfChannelList.h>
#include <ImfFrameBuffer.h>
#include <ImfHeader.h>
#include <ImfIO.h>
#include <ImfInputFile.h>
#include <ImfOutputFile.h>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_replace.h"
#include "sm4depth/atomic_file.h"
#include "sm4depth/readable_file.h"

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

namespace {

// n floats of depth as `encoding`'s little-endian bytes at dst.
void EncodeValues(const float* src, size_t n, DepthEncoding encoding, char* dst) {
  // x86 and ARM Linux are little-endian: the in-memory layout is the wire layout.
  static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__, "little-endian host assumed");
  if (n == 0) return;
  switch (encoding) {
    case DepthEncoding::kFloat32:
      std::memcpy(dst, src, n * sizeof(float));
      break;
    case DepthEncoding::kFloat16: {
      // OpenCV's conversion (round to nearest even), as for a whole map.
      const cv::Mat from(1, static_cast<int>(n), CV_32F, const_cast<float*>(src));
      cv::Mat half(1, static_cast<int>(n), CV_16F, dst);
      from.convertTo(half, CV_16F);
      break;
    }
    case DepthEncoding::kUint16Mm: {
      auto* out = reinterpret_cast<uint16_t*>(dst);
      for (size_t i = 0; i < n; ++i) out[i] = ToMillimetres(src[i]);
      break;
    }
  }
}

}  // namespace

void EncodeDepthInto(const cv::Mat& depth_m, DepthEncoding encoding, std::string* out) {
  cv::Mat d = Continuous32F(depth_m);
  out->resize(d.total() * DepthEncodingBytesPerPixel(encoding));
  EncodeValues(d.ptr<float>(), d.total(), encoding, out->data());
}

std::string EncodeDepth(const cv::Mat& depth_m, DepthEncoding encoding) {
  std::string out;
  EncodeDepthInto(depth_m, encoding, &out);
  return out;
}

void EncodeDepthOnOriginal(const cv::Mat& aligned_depth, const FovAlignment& a,
                           DepthEncoding encoding, std::string* out) {
  const size_t bpp = static_cast<size_t>(DepthEncodingBytesPerPixel(encoding));
  const size_t row_bytes = static_cast<size_t>(a.image_width) * bpp;
  // Zero bytes are 0 m in every encoding: the pixels the rectangle does not reach.
  out->assign(row_bytes * static_cast<size_t>(a.image_height), '\0');
  const PixelRect in = a.valid_region();
  MapToOriginalRows(aligned_depth, a, [&](int64_t y, const float* values) {
    EncodeValues(values, static_cast<size_t>(in.width), encoding,
                 out->data() + static_cast<size_t>(y) * row_bytes + static_cast<size_t>(in.x) * bpp);
  });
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

// ---- EXR (OpenEXR) ---------------------------------------------------------------------------
// Depth goes out as one FLOAT channel "Y" (OpenEXR's name for a luminance-only image, which is
// what viewers show a single channel as), single part, uncompressed scanlines (why: at
// DepthFileFormat::kExr), data window = display window = the map. OpenEXR reports every
// failure by throwing (Iex::BaseExc, a std::exception); nothing here lets one escape: each
// becomes an absl::Status.

// Larger data windows are refused before any allocation: 2^28 pixels are 1 GiB of floats,
// far past any depth map, and a hostile header may claim anything.
constexpr int64_t kMaxExrPixels = int64_t{1} << 28;

// Imf::OutputFile into memory: EncodeDepthFile returns the file's bytes. OpenEXR writes the
// header and a placeholder line-offset table, then the blocks, and seeks back to fill in the
// table when the OutputFile is destroyed: write() must overwrite at the position rather than
// append, and the bytes are complete only after the file object is gone.
class MemoryOStream final : public Imf::OStream {
 public:
  MemoryOStream() : Imf::OStream("<memory>") {}
  void write(const char c[], int n) override {
    const size_t end = pos_ + static_cast<size_t>(n);
    if (end > bytes_.size()) bytes_.resize(end);
    std::memcpy(&bytes_[pos_], c, static_cast<size_t>(n));
    pos_ = end;
  }
  uint64_t tellp() override { return pos_; }
  void seekp(uint64_t pos) override { pos_ = static_cast<size_t>(pos); }
  std::string Take() { return std::move(bytes_); }

 private:
  std::string bytes_;
  size_t pos_ = 0;
};

// Imf::InputFile from bytes in memory. OpenEXR seeks to the offsets the file names, which may
// point anywhere: a read past the end throws, as IStream's contract asks.
class MemoryIStream final : public Imf::IStream {
 public:
  MemoryIStream(const std::string& name, absl::string_view bytes)
      : Imf::IStream(name.c_str()), bytes_(bytes) {}
  bool read(char c[], int n) override {
    if (n < 0 || pos_ > bytes_.size() || bytes_.size() - pos_ < static_cast<uint64_t>(n)) {
      throw Iex::InputExc("unexpected end of file");
    }
    std::memcpy(c, bytes_.data() + pos_, static_cast<size_t>(n));
    pos_ += static_cast<uint64_t>(n);
    return pos_ < bytes_.size();  // false once the last byte is read
  }
  uint64_t tellg() override { return pos_; }
  void seekg(uint64_t pos) override { pos_ = pos; }  // past the end: the next read throws

 private:
  absl::string_view bytes_;
  uint64_t pos_ = 0;
};

// Exception messages as one line of an error.
std::string OneLine(const char* what) {
  return absl::StrReplaceAll(what, {{"\r\n", " "}, {"\n", " "}, {"\r", " "}});
}

absl::StatusOr<std::string> EncodeExr(const cv::Mat& d) {
  try {
    Imf::Header header(d.cols, d.rows);  // data window = display window, pixel aspect 1
    header.compression() = Imf::NO_COMPRESSION;  // Header's default is ZIP
    header.channels().insert("Y", Imf::Channel(Imf::FLOAT));
    Imf::FrameBuffer frame;
    frame.insert("Y", Imf::Slice::Make(Imf::FLOAT, d.data, header.dataWindow(), sizeof(float),
                                       d.step[0]));
    MemoryOStream out;
    {
      Imf::OutputFile file(out, header);
      file.setFrameBuffer(frame);
      file.writePixels(d.rows);
    }  // here the line-offset table is written
    return out.Take();
  } catch (const std::exception& e) {
    return absl::InternalError(absl::StrCat("EXR encoding failed: ", OneLine(e.what())));
  }
}

// Any EXR OpenEXR reads as scanlines (scanline or tiled, any compression; of a multi-part file
// the first part) whose depth is a channel "Y", or its only channel, of FLOAT or HALF (HALF is
// widened to float by OpenEXR). The map is the data window.
absl::StatusOr<cv::Mat> DecodeExr(const std::string& path, absl::string_view bytes) {
  auto unsupported = [&](const std::string& why) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": unsupported EXR (", why, ")"));
  };
  try {
    MemoryIStream in(path, bytes);
    Imf::InputFile file(in);
    const Imath::Box2i window = file.header().dataWindow();
    const int64_t w = int64_t{window.max.x} - window.min.x + 1;
    const int64_t h = int64_t{window.max.y} - window.min.y + 1;
    if (w <= 0 || h <= 0 || w * h > kMaxExrPixels) {
      return unsupported(absl::StrCat("data window of ", w, " x ", h, " pixels"));
    }
    const Imf::ChannelList& channels = file.header().channels();
    std::string name = "Y";
    const Imf::Channel* channel = channels.findChannel(name);
    std::vector<std::string> names;
    for (auto it = channels.begin(); it != channels.end(); ++it) names.emplace_back(it.name());
    if (channel == nullptr && names.size() == 1) {
      name = names[0];
      channel = channels.findChannel(name);
    }
    if (channel == nullptr) {
      return unsupported(absl::StrCat("no channel Y and ", names.size(), " channels (",
                                      absl::StrJoin(names, ", "),
                                      "): depth is a channel Y or the only channel"));
    }
    if (channel->type != Imf::FLOAT && channel->type != Imf::HALF) {
      return unsupported(absl::StrCat("channel ", name, " holds integers; depth is FLOAT or HALF"));
    }
    if (channel->xSampling != 1 || channel->ySampling != 1) {
      return unsupported(absl::StrCat("channel ", name, " is subsampled"));
    }
    cv::Mat out(static_cast<int>(h), static_cast<int>(w), CV_32F);
    Imf::FrameBuffer frame;
    // Slice::Make takes the data window's origin into account (it may be anywhere).
    frame.insert(name, Imf::Slice::Make(Imf::FLOAT, out.data, window, sizeof(float), out.step[0]));
    file.setFrameBuffer(frame);
    file.readPixels(window.min.y, window.max.y);
    return out;
  } catch (const std::exception& e) {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": not a readable EXR file (", OneLine(e.what()), ")"));
  }
}

// PFM, byte for byte as OpenCV 4.6's writer makes it: "Pf\n<w> <h>\n-1\n" (one channel,
// little-endian), then the rows bottom to top.
// TRAP: cv::imencode(".pfm") cannot encode to memory: it writes a temporary file
// ($OPENCV_TEMP_PATH, else /tmp), does not check that write, and reads back what is there. A
// full /tmp (or a file size limit) gave a cut-short depth file under its name, and exit 0; a
// read-only /tmp gave none. DepthFiles.PfmIsOpenCvsBytesWithNoTemporaryFile holds both.
std::string EncodePfm(const cv::Mat& depth_m) {
  static_assert(sizeof(float) == 4);
  const uint16_t one = 1;
  uint8_t low = 0;
  std::memcpy(&low, &one, 1);
  const bool little_endian = low == 1;
  std::string out = absl::StrCat("Pf\n", depth_m.cols, " ", depth_m.rows, "\n",
                                 little_endian ? "-1" : "1", "\n");
  const size_t row_bytes = static_cast<size_t>(depth_m.cols) * sizeof(float);
  out.reserve(out.size() + row_bytes * static_cast<size_t>(depth_m.rows));
  for (int y = depth_m.rows - 1; y >= 0; --y) {
    out.append(reinterpret_cast<const char*>(depth_m.ptr<float>(y)), row_bytes);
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
      case DepthFileFormat::kExr: return EncodeExr(depth_m);
      case DepthFileFormat::kPfm: return EncodePfm(depth_m);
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
    auto bytes = ReadWholeFile(path, kMaxImageFileBytes, "depth file");
    if (!bytes.ok()) return bytes.status();
    return DecodeExr(path, *bytes);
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
