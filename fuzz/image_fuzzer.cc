// The image header guard: ReadImageHeader and DecodeImage (core/image_decode.cc), the one
// decode path of the server, the client and the CLI.
//
// Contracts checked beyond "no crash, no sanitizer report":
// - DecodeImage succeeds only for an image whose header ReadImageHeader also reads, and then
//   returns exactly the header's size as 8-bit BGR;
// - a header over the pixel limit is RESOURCE_EXHAUSTED, refused before OpenCV runs: with a
//   limit of 1 Mpx, scripts/fuzz.sh runs this target with -malloc_limit_mb=64, so an allocation
//   sized by a header the guard should have refused is reported as a crash;
// - every refusal is INVALID_ARGUMENT or RESOURCE_EXHAUSTED with a message.
#include <cstddef>
#include <cstdint>

#include <opencv2/core/mat.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"
#include "fuzz_check.h"
#include "sm4depth/image_decode.h"

namespace {
constexpr int64_t kMaxPixels = 1 << 20;
}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace sm4depth;
  const absl::string_view bytes(reinterpret_cast<const char*>(data), size);
  auto header = ReadImageHeader(bytes);
  if (header.ok()) {
    FUZZ_CHECK(header->codec == SniffImageCodec(bytes) && header->codec != ImageCodec::kUnknown);
    FUZZ_CHECK(header->width > 0 && header->height > 0);
  } else {
    FUZZ_CHECK(header.status().code() == absl::StatusCode::kInvalidArgument);
  }

  auto image = DecodeImage(bytes, kMaxPixels);
  FuzzLog("image", image.status(),
          header.ok() ? absl::StrCat(ImageCodecName(header->codec), " header ", header->width, "x",
                                     header->height)
                      : "");
  if (image.ok()) {
    FUZZ_CHECK(header.ok());
    FUZZ_CHECK(image->cols == header->width && image->rows == header->height);
    FUZZ_CHECK(image->type() == CV_8UC3);
    return 0;
  }
  const absl::StatusCode code = image.status().code();
  FUZZ_CHECK(code == absl::StatusCode::kInvalidArgument ||
             code == absl::StatusCode::kResourceExhausted);
  FUZZ_CHECK(!image.status().message().empty());
  if (header.ok() && int64_t{header->width} * header->height > kMaxPixels) {
    FUZZ_CHECK(code == absl::StatusCode::kResourceExhausted);
  }
  return 0;
}
