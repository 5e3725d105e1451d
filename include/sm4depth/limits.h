// Limits shared by the decode path, the alignment and the service.
#ifndef SM4DEPTH_LIMITS_H_
#define SM4DEPTH_LIMITS_H_

#include <cstdint>

namespace sm4depth {

// Default limit on decoded and aligned pixels per frame (an 8K frame has 33 M).
inline constexpr int64_t kDefaultMaxFramePixels = 40'000'000;

// Default gRPC message limit, both ways, for the server and the client library alike. A 4K
// float32 depth map is 33.2 MB; 64 MiB leaves room for it and for a 4K raw frame.
inline constexpr int64_t kDefaultMaxMessageBytes = 64 << 20;

}  // namespace sm4depth

#endif  // SM4DEPTH_LIMITS_H_
