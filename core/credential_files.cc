#include "sm4depth/credential_files.h"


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
  return text;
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
