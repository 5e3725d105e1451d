// Transport security and authentication of sm4depth-server: TLS (certificates re-read from
// their files while serving), mTLS, bearer tokens, and the rule for plain text.
#ifndef SM4DEPTH_SERVER_SECURITY_H_
#define SM4DEPTH_SERVER_SECURITY_H_

#include <grpcpp/security/server_credentials.h>

#include <sys/socket.h>

#include <memory>
#include <string>

#include "absl/status/statusor.h"

namespace sm4depth::server {

struct SecurityOptions {
  std::string tls_cert;       // PEM certificate chain; with tls_key: TLS
  std::string tls_key;        // PEM private key
  std::string tls_client_ca;  // PEM roots: client certificates required and verified (mTLS)
  int tls_reload_interval_s = 60;  // how often the three files are checked for new contents
  bool insecure = false;           // plain text accepted on an address that is not loopback
  std::string auth_token_file;     // one token per line ('#' comments); re-read when it changes
};

// True for 127.0.0.0/8, [::1] and localhost (what a plain-text server may listen on without
// --insecure).
bool IsLoopbackListenAddress(const std::string& listen);

// A listen address taken apart: HOST:PORT, [V6]:PORT, with or without gRPC's ipv4:/ipv6:
// prefix; unix:PATH and unix-abstract:NAME have no host or port. The port must be a number in
// 0..65535 (0: any free port). Trap: gRPC takes "127.0.0.1:99999" and listens on port
// 99999 - 65536 = 34463 without a word. `flag` names the address in the error.
struct ListenAddress {
  bool unix_socket = false;
  std::string host;  // without brackets; may be empty (every interface)
  int port = 0;
};
absl::StatusOr<ListenAddress> ParseListenAddress(const std::string& flag,
                                                 const std::string& listen);

// The socket address to bind for a TCP listen address (getaddrinfo, passive: an empty host is
// every interface). `flag` and the address name it in the error.
struct BindAddress {
  sockaddr_storage addr{};
  socklen_t length = 0;
  int family = 0;
  int port = 0;  // as given (0: the system picks one at bind)
};
absl::StatusOr<BindAddress> ResolveForBinding(const std::string& flag, const std::string& listen);

struct ServerCredentials {
  std::shared_ptr<grpc::ServerCredentials> credentials;
  bool tls = false;
  std::string description;  // "TLS", "mTLS", "plain text"; ", tokens" appended
};

// Checks the options and the files (readable, PEM of the right kind), then builds the
// credentials. Refused: a key without a certificate (or the reverse), a client CA or tokens
// without TLS (gRPC sends no token over plain text, and a token there is readable on the wire),
// and plain text on an address that is not loopback unless `insecure`.
absl::StatusOr<ServerCredentials> MakeServerCredentials(const SecurityOptions& options,
                                                        const std::string& listen);

// TLS's files as they are now: the certificate and key readable PEM of their kinds and one
// pair, the client CA (when given) readable PEM. At start-up and at every reload.
absl::Status CheckTlsFiles(const SecurityOptions& options);

// The header every RPC but health must carry when tokens are on.
inline constexpr char kAuthorizationHeader[] = "authorization";

}  // namespace sm4depth::server

#endif  // SM4DEPTH_SERVER_SECURITY_H_
