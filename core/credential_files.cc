#include "sm4depth/credential_files.h"

#include <openssl/bio.h>
#include <openssl/err.h>
#include <openssl/pem.h>
#include <openssl/x509.h>

#include <memory>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "sm4depth/readable_file.h"

namespace sm4depth {
namespace {

absl::StatusOr<std::string> ReadSmallFile(const std::string& path, absl::string_view flag) {
  // "cannot read --tls-ca PATH: Is a directory"
  auto text = ReadWholeFile(path, 1 << 20, flag);
  if (!text.ok()) return absl::InvalidArgumentError(text.status().message());
  return *text;
}

// OpenSSL's reason for the last failure on this thread ("bad base64 decode"), its queue
// cleared.
std::string OpenSslReason() {
  const unsigned long e = ERR_peek_last_error();
  std::string why = e != 0 && ERR_reason_error_string(e) != nullptr ? ERR_reason_error_string(e)
                                                                    : "not readable";
  ERR_clear_error();
  return why;
}

struct BioFree {
  void operator()(BIO* b) const { BIO_free(b); }
};
struct X509Free {
  void operator()(X509* x) const { X509_free(x); }
};
struct KeyFree {
  void operator()(EVP_PKEY* k) const { EVP_PKEY_free(k); }
};
using Bio = std::unique_ptr<BIO, BioFree>;
using Certificate = std::unique_ptr<X509, X509Free>;
using PrivateKey = std::unique_ptr<EVP_PKEY, KeyFree>;

Bio MemoryBio(const std::string& text) {
  return Bio(BIO_new_mem_buf(text.data(), static_cast<int>(text.size())));
}

// No passphrase prompt: OpenSSL's default callback asks on the terminal for an encrypted key.
int NoPassphrase(char*, int, int, void*) { return 0; }

// The first certificate of the text.
Certificate FirstCertificate(const std::string& text) {
  Bio bio = MemoryBio(text);
  return Certificate(bio ? PEM_read_bio_X509(bio.get(), nullptr, NoPassphrase, nullptr)
                         : nullptr);
}

PrivateKey ReadPrivateKey(const std::string& text) {
  Bio bio = MemoryBio(text);
  return PrivateKey(bio ? PEM_read_bio_PrivateKey(bio.get(), nullptr, NoPassphrase, nullptr)
                        : nullptr);
}

}  // namespace

absl::StatusOr<std::string> ReadPemFile(const std::string& path, absl::string_view flag,
                                        PemKind kind) {
  auto text = ReadSmallFile(path, flag);
  if (!text.ok()) return text.status();
  const bool has_cert = absl::StrContains(*text, "-----BEGIN CERTIFICATE-----");
  const bool has_key = absl::StrContains(*text, "PRIVATE KEY-----");
  if (kind == PemKind::kPrivateKey && !has_key) {
    return absl::InvalidArgumentError(
        absl::StrCat(flag, " ", path, ": no PEM private key in it (-----BEGIN ... PRIVATE KEY)"));
  }
  if (kind == PemKind::kCertificate && !has_cert) {
    return absl::InvalidArgumentError(absl::StrCat(
        flag, " ", path, ": no PEM certificate in it (-----BEGIN CERTIFICATE-----)",
        has_key ? "; it holds a private key (are the certificate and the key swapped?)" : ""));
  }
  // Parsed, not only its markers: gRPC takes a corrupt one without a word at start-up, logs
  // "Invalid private key" and fails every handshake, while health checks and /healthz said
  // the server was fine.
  // TRAP: PEM_read_bio_X509 and _PrivateKey also take a file whose body is cut or garbled after
  // a good first block; gRPC reads every certificate of a chain, so each one is parsed here.
  if (kind == PemKind::kPrivateKey) {
    if (!ReadPrivateKey(*text)) {
      return absl::InvalidArgumentError(absl::StrCat(
          flag, " ", path, ": its private key does not parse (", OpenSslReason(),
          "; corrupt, truncated, or encrypted with a passphrase, which gRPC cannot use)"));
    }
  } else {
    Bio bio = MemoryBio(*text);
    int read = 0;
    while (bio) {
      Certificate c(PEM_read_bio_X509(bio.get(), nullptr, NoPassphrase, nullptr));
      if (!c) break;
      ++read;
    }
    const unsigned long e = ERR_peek_last_error();
    const bool at_end =
        e == 0 || (ERR_GET_LIB(e) == ERR_LIB_PEM && ERR_GET_REASON(e) == PEM_R_NO_START_LINE);
    if (read == 0 || !at_end) {
      return absl::InvalidArgumentError(absl::StrCat(
          flag, " ", path, ": ", read == 0 ? "its" : "a", " PEM certificate does not parse (",
          OpenSslReason(), "; corrupt or truncated)"));
    }
    ERR_clear_error();
  }
  return text;
}

absl::Status CheckKeyPair(const std::string& certificate_pem, const std::string& key_pem,
                          absl::string_view cert_flag, const std::string& cert_path,
                          absl::string_view key_flag, const std::string& key_path) {
  Certificate cert = FirstCertificate(certificate_pem);
  PrivateKey key = ReadPrivateKey(key_pem);
  if (!cert || !key) {
    ERR_clear_error();
    return absl::InvalidArgumentError(absl::StrCat(cert_flag, " ", cert_path, " and ", key_flag,
                                                   " ", key_path, ": not readable as a pair"));
  }
  if (X509_check_private_key(cert.get(), key.get()) != 1) {
    ERR_clear_error();
    return absl::InvalidArgumentError(absl::StrCat(
        key_flag, " ", key_path, " is not the private key of the certificate in ", cert_flag,
        " ", cert_path, " (from another pair, or an older one?)"));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::vector<std::string>> ReadTokenFile(const std::string& path,
                                                       absl::string_view flag) {
  auto text = ReadSmallFile(path, flag);
  if (!text.ok()) return text.status();
  std::vector<std::string> tokens;
  int line_no = 0;
  for (absl::string_view line : absl::StrSplit(*text, '\n')) {
    ++line_no;
    line = absl::StripAsciiWhitespace(line);
    if (line.empty() || line.front() == '#') continue;
    for (char c : line) {
      if (c <= 0x20 || c >= 0x7f) {
        return absl::InvalidArgumentError(absl::StrCat(
            flag, " ", path, " line ", line_no, ": a token is printable ASCII without spaces"));
      }
    }
    tokens.emplace_back(line);
  }
  if (tokens.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat(flag, " ", path, ": no token in it (one per line)"));
  }
  return tokens;
}

}  // namespace sm4depth
