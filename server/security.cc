#include "security.h"

#include <grpcpp/security/auth_metadata_processor.h>
#include <grpcpp/security/tls_certificate_provider.h>
#include <grpcpp/security/tls_credentials_options.h>
#include <arpa/inet.h>
#include <netdb.h>
#include <sys/stat.h>

#include <chrono>
#include <cstring>
#include <mutex>
#include <vector>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "sm4depth/credential_files.h"
#include "spdlog/spdlog.h"

namespace sm4depth::server {
namespace {

// Time depends on the presented token's length only, never on where it first differs.
bool ConstantTimeEquals(absl::string_view presented, absl::string_view known) {
  unsigned char diff = presented.size() == known.size() ? 0 : 1;
  const size_t n = known.empty() ? 1 : known.size();
  for (size_t i = 0; i < presented.size(); ++i) {
    const unsigned char k = known.empty() ? 0 : static_cast<unsigned char>(known[i % n]);
    diff |= static_cast<unsigned char>(presented[i]) ^ k;
  }
  return diff == 0;
}

// The file's tokens (credential_files.h), with a warning for each short one.
absl::StatusOr<std::vector<std::string>> ParseTokenFile(const std::string& path) {
  auto tokens = ReadTokenFile(path, "--auth-token-file");
  if (!tokens.ok()) return tokens.status();
  for (const std::string& token : *tokens) {
    if (token.size() < 16) {
      spdlog::warn("--auth-token-file {}: a token of {} characters is easy to guess; use at "
                   "least 32 random ones (openssl rand -hex 32)",
                   path, token.size());
    }
  }
  return tokens;
}

// Bearer tokens, checked by gRPC for every call before any handler (or reflection) sees it.
// The file is re-read when it changes (looked at most once a second), so tokens rotate without
// a restart; a file that cannot be read then keeps the tokens in force and says so.
class TokenAuthProcessor : public grpc::AuthMetadataProcessor {
 public:
  TokenAuthProcessor(std::string path, std::vector<std::string> tokens, struct stat st)
      : path_(std::move(path)), tokens_(std::move(tokens)), stat_(st) {}

  // Cheap and never waits: runs on gRPC's own thread, not a separate pool.
  bool IsBlocking() const override { return false; }

  grpc::Status Process(const InputMetadata& auth_metadata, grpc::AuthContext*,
                       OutputMetadata* consumed, OutputMetadata*) override {
    // Health answers without a token: probes (kubelet, the image's HEALTHCHECK) carry none.
    auto path = auth_metadata.find(":path");
    if (path != auth_metadata.end() &&
        absl::StartsWith(absl::string_view(path->second.data(), path->second.size()),
                         "/grpc.health.v1.Health/")) {
      return grpc::Status::OK;
    }
    auto header = auth_metadata.find(kAuthorizationHeader);
    if (header == auth_metadata.end()) {
      return grpc::Status(grpc::StatusCode::UNAUTHENTICATED,
                          "this server needs 'authorization: Bearer <token>'");
    }
    absl::string_view value(header->second.data(), header->second.size());
    if (!absl::ConsumePrefix(&value, "Bearer ")) {
      return grpc::Status(grpc::StatusCode::UNAUTHENTICATED,
                          "authorization is not 'Bearer <token>'");
    }
    bool match = false;
    for (const std::string& token : Tokens()) match |= ConstantTimeEquals(value, token);
    if (!match) {
      return grpc::Status(grpc::StatusCode::UNAUTHENTICATED, "the token is not known here");
    }
    // Handlers never see the token (nor would a log of the call's metadata).
    consumed->insert(std::make_pair(std::string(kAuthorizationHeader), std::string(value)));
    return grpc::Status::OK;
  }

 private:
  std::vector<std::string> Tokens() {
    std::lock_guard<std::mutex> lock(mu_);
    const auto now = std::chrono::steady_clock::now();
    if (now - last_check_ < std::chrono::seconds(1)) return tokens_;
    last_check_ = now;
    struct stat st {};
    if (::stat(path_.c_str(), &st) != 0) {
      if (!missing_reported_) {
        spdlog::warn("--auth-token-file {} is gone; the tokens read before stay in force", path_);
        missing_reported_ = true;
      }
      return tokens_;
    }
    missing_reported_ = false;
    if (st.st_mtim.tv_sec == stat_.st_mtim.tv_sec && st.st_mtim.tv_nsec == stat_.st_mtim.tv_nsec &&
        st.st_size == stat_.st_size && st.st_ino == stat_.st_ino) {
      return tokens_;
    }
    auto tokens = ParseTokenFile(path_);
    if (!tokens.ok()) {
      spdlog::warn("{}; the tokens read before stay in force",
                   std::string(tokens.status().message()));
    } else {
      tokens_ = std::move(*tokens);
      spdlog::info("--auth-token-file {} re-read: {} token(s)", path_, tokens_.size());
    }
    stat_ = st;
    return tokens_;
  }

  const std::string path_;
  std::mutex mu_;
  std::vector<std::string> tokens_;
  struct stat stat_;
  std::chrono::steady_clock::time_point last_check_ = std::chrono::steady_clock::now();
  bool missing_reported_ = false;
};

}  // namespace

absl::StatusOr<ListenAddress> ParseListenAddress(const std::string& flag,
                                                 const std::string& listen) {
  ListenAddress out;
  if (absl::StartsWith(listen, "unix:") || absl::StartsWith(listen, "unix-abstract:")) {
    out.unix_socket = true;
    return out;
  }
  std::string rest = listen;
  if (absl::StartsWith(rest, "ipv4:") || absl::StartsWith(rest, "ipv6:")) rest = rest.substr(5);
  const size_t bracket = rest.rfind(']');
  const size_t colon = rest.rfind(':');
  const bool has_port =
      colon != std::string::npos && (bracket == std::string::npos || colon > bracket);
  const std::string digits = has_port ? rest.substr(colon + 1) : "";
  if (digits.empty() || digits.size() > 5 ||
      digits.find_first_not_of("0123456789") != std::string::npos ||
      !absl::SimpleAtoi(digits, &out.port) || out.port > 65535) {
    return absl::InvalidArgumentError(absl::StrCat(
        flag, " must be HOST:PORT with a port in 0..65535 (0: any free port), got '", listen, "'"));
  }
  out.host = rest.substr(0, colon);
  if (out.host.size() >= 2 && out.host.front() == '[' && out.host.back() == ']') {
    out.host = out.host.substr(1, out.host.size() - 2);
  }
  return out;
}

absl::StatusOr<BindAddress> ResolveForBinding(const std::string& flag, const std::string& listen) {
  auto address = ParseListenAddress(flag, listen);
  if (!address.ok()) return address.status();
  if (address->unix_socket) {
    return absl::InvalidArgumentError(absl::StrCat(flag, " ", listen, ": a TCP address is needed"));
  }
  addrinfo hints{};
  hints.ai_family = AF_UNSPEC;
  hints.ai_socktype = SOCK_STREAM;
  hints.ai_flags = AI_PASSIVE | AI_NUMERICSERV;
  addrinfo* res = nullptr;
  const std::string port = std::to_string(address->port);
  const char* host = address->host.empty() ? nullptr : address->host.c_str();
  if (int rc = ::getaddrinfo(host, port.c_str(), &hints, &res); rc != 0) {
    return absl::InvalidArgumentError(absl::StrCat(flag, " ", listen, ": ", ::gai_strerror(rc)));
  }
  BindAddress out;
  std::memcpy(&out.addr, res->ai_addr, res->ai_addrlen);
  out.length = res->ai_addrlen;
  out.family = res->ai_family;
  out.port = address->port;
  ::freeaddrinfo(res);
  return out;
}

bool IsLoopbackListenAddress(const std::string& listen) {
  auto address = ParseListenAddress("", listen);
  if (!address.ok()) return false;
  if (address->unix_socket) return true;
  const std::string host = absl::AsciiStrToLower(address->host);
  if (host == "localhost") return true;
  // A literal address only. TRAP: "starts with 127." took the name 127.attacker.example for
  // loopback, and plain text was served without --insecure wherever that name pointed.
  in_addr v4{};
  if (::inet_pton(AF_INET, host.c_str(), &v4) == 1) return (ntohl(v4.s_addr) >> 24) == 127;
  in6_addr v6{};
  return ::inet_pton(AF_INET6, host.c_str(), &v6) == 1 && IN6_IS_ADDR_LOOPBACK(&v6);
}

absl::Status CheckTlsFiles(const SecurityOptions& o) {
  auto cert_pem = ReadPemFile(o.tls_cert, "--tls-cert", PemKind::kCertificate);
  if (!cert_pem.ok()) return cert_pem.status();
  auto key_pem = ReadPemFile(o.tls_key, "--tls-key", PemKind::kPrivateKey);
  if (!key_pem.ok()) return key_pem.status();
  if (absl::Status st =
          CheckKeyPair(*cert_pem, *key_pem, "--tls-cert", o.tls_cert, "--tls-key", o.tls_key);
      !st.ok()) {
    return st;
  }
  if (!o.tls_client_ca.empty()) {
    auto pem = ReadPemFile(o.tls_client_ca, "--tls-client-ca", PemKind::kCertificate);
    if (!pem.ok()) return pem.status();
  }
  return absl::OkStatus();
}

absl::StatusOr<ServerCredentials> MakeServerCredentials(const SecurityOptions& o,
                                                        const std::string& listen) {
  ServerCredentials out;
  const bool tls = !o.tls_cert.empty() || !o.tls_key.empty();
  if (tls && (o.tls_cert.empty() || o.tls_key.empty())) {
    return absl::InvalidArgumentError("--tls-cert and --tls-key go together");
  }
  if (!tls && !o.tls_client_ca.empty()) {
    return absl::InvalidArgumentError("--tls-client-ca needs TLS: give --tls-cert and --tls-key");
  }
  if (!tls && !o.auth_token_file.empty()) {
    return absl::InvalidArgumentError(
        "--auth-token-file needs TLS (--tls-cert and --tls-key): over plain text a token is "
        "readable by anyone on the path, and gRPC clients refuse to send one");
  }
  if (o.tls_reload_interval_s < 1 || o.tls_reload_interval_s > 86400) {
    return absl::InvalidArgumentError("--tls-reload-interval-s must be 1..86400");
  }
  if (!tls) {
    if (!IsLoopbackListenAddress(listen)) {
      if (!o.insecure) {
        return absl::InvalidArgumentError(absl::StrCat(
            "plain text on ", listen,
            ", which is not loopback: give --tls-cert and --tls-key, or --insecure to serve "
            "unencrypted and unauthenticated (behind a trusted network boundary only)"));
      }
      spdlog::warn("serving PLAIN TEXT on {} (--insecure): frames, depth and metadata travel "
                   "unencrypted and any client is accepted",
                   listen);
    }
    out.credentials = grpc::InsecureServerCredentials();
    out.description = "plain text";
    return out;
  }
  // The files are checked once here so that a wrong path or a swapped certificate and key
  // fail at start-up with the flag's name; gRPC's file watcher itself only logs and then fails
  // every handshake. (The server checks them again at each reload: CheckTlsFiles.)
  if (absl::Status st = CheckTlsFiles(o); !st.ok()) return st;
  // The watcher re-reads the files every interval: a renewed certificate (cert-manager, a
  // Secret's projected volume) is served to new connections without a restart. TRAP: write
  // the new key and certificate atomically (rename), or a connection in between may get a key
  // that does not match the certificate; Kubernetes' projected volumes already swap them so.
  auto provider = std::make_shared<grpc::experimental::FileWatcherCertificateProvider>(
      o.tls_key, o.tls_cert, o.tls_client_ca, static_cast<unsigned>(o.tls_reload_interval_s));
  grpc::experimental::TlsServerCredentialsOptions options(provider);
  options.watch_identity_key_cert_pairs();
  if (!o.tls_client_ca.empty()) {
    options.watch_root_certs();
    options.set_cert_request_type(GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY);
  } else {
    options.set_cert_request_type(GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE);
  }
  out.credentials = grpc::experimental::TlsServerCredentials(options);
  if (!out.credentials) return absl::InternalError("gRPC could not build TLS credentials");
  out.tls = true;
  out.description = o.tls_client_ca.empty() ? "TLS" : "mTLS";
  if (!o.auth_token_file.empty()) {
    auto tokens = ParseTokenFile(o.auth_token_file);
    if (!tokens.ok()) return tokens.status();
    struct stat st {};
    ::stat(o.auth_token_file.c_str(), &st);
    out.credentials->SetAuthMetadataProcessor(
        std::make_shared<TokenAuthProcessor>(o.auth_token_file, std::move(*tokens), st));
    absl::StrAppend(&out.description, ", tokens");
  }
  return out;
}

}  // namespace sm4depth::server
