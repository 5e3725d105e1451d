// The small files TLS and token authentication read, checked the same way by the server and
// the client library: readable, at most 1 MiB, PEM of the right kind, tokens one per line.
// Errors are INVALID_ARGUMENT naming the flag and the path.
#ifndef SM4DEPTH_CREDENTIAL_FILES_H_
#define SM4DEPTH_CREDENTIAL_FILES_H_

#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace sm4depth {

enum class PemKind { kCertificate, kPrivateKey };

// The file's text when it holds PEM of that kind that parses (OpenSSL): every certificate of
// a chain, or the private key (a key where a certificate belongs is named: swapped --tls-cert
// and --tls-key; an encrypted key is refused, gRPC has no passphrase).
absl::StatusOr<std::string> ReadPemFile(const std::string& path, absl::string_view flag,
                                        PemKind kind);

// Whether the key (PEM) is the private key of the chain's first certificate (PEM): a key from
// another pair made every handshake fail, after a start-up that said nothing.
absl::Status CheckKeyPair(const std::string& certificate_pem, const std::string& key_pem,
                          absl::string_view cert_flag, const std::string& cert_path,
                          absl::string_view key_flag, const std::string& key_path);

// Every token of the file, in order: one per line, blank lines and '#' comments skipped, each
// printable ASCII without spaces (what an HTTP/2 header carries after "Bearer "). At least one.
absl::StatusOr<std::vector<std::string>> ReadTokenFile(const std::string& path,
                                                       absl::string_view flag);

}  // namespace sm4depth

#endif  // SM4DEPTH_CREDENTIAL_FILES_H_
