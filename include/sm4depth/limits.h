// Limits shared by the decode path, the alignment and the service.
#ifndef SM4DEPTH_LIMITS_H_
#define SM4DEPTH_LIMITS_H_

#include <cstdint>

namespace sm4depth {

// Default limit on decoded and aligned pixels per frame (an 8K frame has 33 M).
inline constexpr int64_t kDefaultMaxFramePixels = 40'000'000;

// Image and depth files larger than this are refused before they are read (40 M pixels of
// uncompressed 16-bit RGBA PNG are 320 MB).
inline constexpr int64_t kMaxImageFileBytes = int64_t{1} << 30;

// Default gRPC message limit, both ways, for the server and the client library alike. A 4K
// float32 depth map is 33.2 MB; 64 MiB leaves room for it and for a 4K raw frame.
inline constexpr int64_t kDefaultMaxMessageBytes = 64 << 20;
// The range --max-message-bytes (server and client) takes: 1 MiB to 2 GiB - 1.
inline constexpr int64_t kMinMaxMessageBytes = int64_t{1} << 20;
inline constexpr int64_t kMaxMaxMessageBytes = (int64_t{1} << 31) - 1;

// Keepalive, matched between the two sides. Clients ping every kClientKeepaliveTimeMs (also
// without calls, so a dead server is noticed between videos) and give up after
// kKeepaliveTimeoutMs without an answer. TRAP: a server that receives pings more often than its
// minimum interval answers GOAWAY "too_many_pings" and drops the connection, so the server's
// minimum must stay below the clients' interval.
inline constexpr int kClientKeepaliveTimeMs = 20'000;
inline constexpr int kKeepaliveTimeoutMs = 10'000;
inline constexpr int kServerMinPingIntervalMs = 10'000;
// The server's own pings, to find clients that vanished without closing their streams.
inline constexpr int kServerKeepaliveTimeMs = 60'000;

}  // namespace sm4depth

#endif  // SM4DEPTH_LIMITS_H_
