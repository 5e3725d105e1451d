// DepthClient: sessions and unary calls to sm4depth-server over gRPC.
//
// A remote session is one driver thread that runs "attempts": a StreamDepth call whose writer
// (the driver) sends every frame without an answer, oldest first, and whose reader thread hands
// answers to the ordered session. The server answers in arrival order, so an answer must be for
// the oldest unanswered frame. An attempt ends when the stream breaks (server killed: UNAVAILABLE),
// when the server says a frame is UNAVAILABLE (it is draining or not serving: the stream is
// given up at once), or when the session is done. Then, after a backoff, a new attempt re-sends
// what is still unanswered, on the SERVING server (client-side health checking) that carries the
// fewest of this client's streams, another than the one that broke where there is one. Nothing is answered twice: an attempt's reader is joined
// before the next attempt starts.
#include <arpa/inet.h>
#include <netdb.h>
#include <sys/socket.h>

#include <grpc/support/log.h>
#include <grpcpp/grpcpp.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <functional>
#include <limits>
#include <random>
#include <set>
#include <thread>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "ordered_session.h"
#include "sm4depth/client.h"
#include "sm4depth/credential_files.h"
#include "sm4depth/v1/depth_service.grpc.pb.h"

namespace sm4depth {

namespace {

using client_internal::Clock;
using client_internal::OrderedSession;

constexpr char kHealthServiceName[] = "sm4depth.v1.DepthService";

absl::Status FromGrpc(const grpc::Status& s) {
  if (s.ok()) return absl::OkStatus();
  return absl::Status(static_cast<absl::StatusCode>(s.error_code()), s.error_message());
}

// As FromGrpc, with what this caller sets to give a token named where the server asks for one
// (server/security.cc's message names no client's setting: the CLI's is --token-file, the
// frei0r plugin's SM4DEPTH_TOKEN_FILE; the plugin said "(--token-file)", a flag it has not).
absl::Status FromGrpc(const grpc::Status& s, const ClientOptions& o) {
  absl::Status st = FromGrpc(s);
  if (absl::IsUnauthenticated(st) && o.token_file.empty() &&
      absl::StartsWith(st.message(), "this server needs 'authorization")) {
    return absl::UnauthenticatedError(
        absl::StrCat(st.message(), ": give one with ", o.names.token_file));
  }
  return st;
}

// Failures worth another stream: the server went away, drained, or the transport broke.
// Anything else (bad request, message too large, unauthenticated, ...) would fail again.
bool Retriable(const absl::Status& s) {
  switch (s.code()) {
    case absl::StatusCode::kUnavailable:
    case absl::StatusCode::kAborted:
    case absl::StatusCode::kCancelled:  // a server shutting down cancels its calls
    case absl::StatusCode::kUnknown:    // "Stream removed" and the like
    case absl::StatusCode::kInternal:   // RST_STREAM, protocol errors
    case absl::StatusCode::kDeadlineExceeded:
      return true;
    default:
      return false;
  }
}

// A server at its --max-streams (depth_service.cc's TooManyStreams says so): another server of
// the list, or this one a little later, may take the stream. It failed the run (exit 2, as a
// bad input) while another server of the list was idle.
bool ServerFull(const absl::Status& s) {
  return absl::IsResourceExhausted(s) && absl::StrContains(s.message(), "its --max-streams");
}

std::string Describe(const absl::Status& s) {
  return absl::StrCat(absl::StatusCodeToString(s.code()), ": ", s.message());
}

// "host:port" with a numeric port; IPv6 literals in brackets.
absl::Status SplitHostPort(const std::string& target, std::string* host, std::string* port) {
  size_t colon = target.rfind(':');
  if (colon == std::string::npos || colon == 0 || colon + 1 == target.size()) {
    return absl::InvalidArgumentError(
        absl::StrCat("server address '", target, "' is not HOST:PORT"));
  }
  *host = target.substr(0, colon);
  *port = target.substr(colon + 1);
  if (host->size() > 2 && host->front() == '[' && host->back() == ']') {
    *host = host->substr(1, host->size() - 2);
  } else if (absl::StrContains(*host, ':') &&
             std::all_of(host->begin(), host->end(), [](char c) {
               return absl::ascii_isxdigit(c) || c == ':' || c == '.' || c == '%';
             })) {
    // TRAP: "::1" was taken as host ":" and port 1, and dialled (exit 1, "Connection refused").
    return absl::InvalidArgumentError(absl::StrCat(
        "server address '", target, "' is not HOST:PORT (an IPv6 address goes in brackets, "
        "its port after them: [", target, "]:PORT)"));
  }
  int p = 0;
  if (!absl::SimpleAtoi(*port, &p) || p < 1 || p > 65535) {
    return absl::InvalidArgumentError(
        absl::StrCat("server address '", target, "' has no valid port (1..65535)"));
  }
  return absl::OkStatus();
}

// One target as given (a HOST:PORT, or a gRPC URI such as dns:///name:port, which gRPC resolves
// and balances over itself with round_robin: a headless Kubernetes service). Several HOST:PORTs
// become one target per address (names resolved once, here; IPv4 where a name has both), each on
// its own channel, so that the client itself chooses where each stream goes.
// `host` is the name as given, which a TLS server's certificate must carry: the target itself
// may be a resolved address.
struct ChannelTarget {
  std::string target;
  std::string host;  // empty: gRPC takes it from the target
};

absl::StatusOr<std::vector<ChannelTarget>> ChannelTargets(const std::string& targets) {
  std::vector<std::string> parts;
  for (absl::string_view p : absl::StrSplit(targets, ',', absl::SkipWhitespace())) {
    parts.emplace_back(absl::StripAsciiWhitespace(p));
  }
  if (parts.empty()) return absl::InvalidArgumentError("no server address given (HOST:PORT)");
  if (parts.size() == 1) {
    if (absl::StrContains(parts[0], "://") || absl::StartsWith(parts[0], "dns:") ||
        absl::StartsWith(parts[0], "ipv4:") || absl::StartsWith(parts[0], "ipv6:") ||
        absl::StartsWith(parts[0], "unix:")) {
      return std::vector<ChannelTarget>{{parts[0], ""}};
    }
    std::string host, port;
    if (absl::Status st = SplitHostPort(parts[0], &host, &port); !st.ok()) return st;
    return std::vector<ChannelTarget>{{parts[0], ""}};
  }
  std::vector<ChannelTarget> out;
  std::set<std::string> seen;
  for (const std::string& t : parts) {
    std::string host, port;
    if (absl::Status st = SplitHostPort(t, &host, &port); !st.ok()) return st;
    addrinfo hints{};
    hints.ai_family = AF_UNSPEC;
    hints.ai_socktype = SOCK_STREAM;
    addrinfo* found = nullptr;
    if (int rc = ::getaddrinfo(host.c_str(), port.c_str(), &hints, &found); rc != 0) {
      return absl::UnavailableError(
          absl::StrCat("cannot resolve server '", host, "': ", ::gai_strerror(rc)));
    }
    std::vector<std::string> host_v4, host_v6;
    for (addrinfo* a = found; a != nullptr; a = a->ai_next) {
      char text[INET6_ADDRSTRLEN] = {0};
      if (a->ai_family == AF_INET) {
        ::inet_ntop(AF_INET, &reinterpret_cast<sockaddr_in*>(a->ai_addr)->sin_addr, text,
                    sizeof(text));
        host_v4.push_back(absl::StrCat("ipv4:", text, ":", port));
      } else if (a->ai_family == AF_INET6) {
        ::inet_ntop(AF_INET6, &reinterpret_cast<sockaddr_in6*>(a->ai_addr)->sin6_addr, text,
                    sizeof(text));
        host_v6.push_back(absl::StrCat("ipv6:[", text, "]:", port));
      }
    }
    ::freeaddrinfo(found);
    // IPv4 where a name has both (localhost): one address per server, not two.
    for (const std::string& a : host_v4.empty() ? host_v6 : host_v4) {
      if (seen.insert(a).second) out.push_back({a, host});
    }
  }
  return out;
}

bool UsesTls(const ClientOptions& o) {
  return o.tls.enabled || !o.tls.ca_file.empty() || !o.tls.cert_file.empty() ||
         !o.tls.key_file.empty() || !o.tls.server_name.empty();
}

// TLS (mTLS with a client certificate) and a bearer token, or plain text.
absl::StatusOr<std::shared_ptr<grpc::ChannelCredentials>> ChannelCredentials(
    const ClientOptions& o) {
  if (o.credentials) {
    std::shared_ptr<grpc::ChannelCredentials> made = o.credentials();
    if (!made) return absl::InvalidArgumentError("the credentials hook returned nothing");
    return made;
  }
  if (o.tls.cert_file.empty() != o.tls.key_file.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat(o.names.tls_cert, " and ", o.names.tls_key, " go together"));
  }
  std::string token;  // the file's first token
  if (!o.token_file.empty()) {
    auto tokens = ReadTokenFile(o.token_file, o.names.token_file);
    if (!tokens.ok()) return tokens.status();
    token = std::move(tokens->front());
  }
  if (!UsesTls(o)) {
    if (!token.empty()) {
      return absl::InvalidArgumentError(absl::StrCat(
          o.names.token_file, " needs TLS: give ", o.names.tls_ca, " (or ", o.names.tls,
          " for the system's roots); a token in plain text is readable on the wire, and gRPC "
          "sends none there"));
    }
    return grpc::InsecureChannelCredentials();
  }
  grpc::SslCredentialsOptions ssl;  // empty roots: gRPC's default (the system's) roots
  if (!o.tls.ca_file.empty()) {
    auto ca = ReadPemFile(o.tls.ca_file, o.names.tls_ca, PemKind::kCertificate);
    if (!ca.ok()) return ca.status();
    ssl.pem_root_certs = std::move(*ca);
  }
  if (!o.tls.cert_file.empty()) {
    auto cert = ReadPemFile(o.tls.cert_file, o.names.tls_cert, PemKind::kCertificate);
    if (!cert.ok()) return cert.status();
    auto key = ReadPemFile(o.tls.key_file, o.names.tls_key, PemKind::kPrivateKey);
    if (!key.ok()) return key.status();
    // A key of another pair: it waited out the connect timeout and said "empty address list".
    if (absl::Status st = CheckKeyPair(*cert, *key, o.names.tls_cert, o.tls.cert_file,
                                       o.names.tls_key, o.tls.key_file);
        !st.ok()) {
      return st;
    }
    ssl.pem_cert_chain = std::move(*cert);
    ssl.pem_private_key = std::move(*key);
  }
  std::shared_ptr<grpc::ChannelCredentials> credentials = grpc::SslCredentials(ssl);
  if (!token.empty()) {
    credentials =
        grpc::CompositeChannelCredentials(credentials, grpc::AccessTokenCredentials(token));
  }
  if (!credentials) return absl::InternalError("gRPC could not build TLS credentials");
  return credentials;
}

std::chrono::milliseconds Backoff(const RetryPolicy& p, int failures) {
  double ms = p.initial_backoff.count() * std::pow(p.multiplier, std::max(0, failures - 1));
  ms = std::min(ms, static_cast<double>(p.max_backoff.count()));
  // +-20 % jitter, so clients that lost the same server do not come back in step.
  thread_local std::minstd_rand rng(std::random_device{}());
  ms *= std::uniform_real_distribution<double>(0.8, 1.2)(rng);
  return std::chrono::milliseconds(static_cast<int64_t>(ms));
}

}  // namespace

namespace client_internal {

// One server address (or one URI gRPC resolves), on its own channel with client-side health
// checking: the channel is READY only while a server behind it is SERVING.
struct Endpoint {
  std::string target;
  std::shared_ptr<grpc::Channel> channel;
  std::unique_ptr<v1::DepthService::Stub> stub;
  std::unique_ptr<grpc::health::v1::Health::Stub> health;
  std::atomic<int> streams{0};  // this client's streams on it now
};

}  // namespace client_internal

using client_internal::Endpoint;

struct DepthClient::Shared {
  ClientOptions options;
  std::vector<std::unique_ptr<Endpoint>> endpoints;
  // Where ties start: at random, so that separate processes with the same list (a CLI run
  // is one stream) spread over it. From 0, every process sent its stream to the first server.
  std::atomic<uint64_t> rotation{std::random_device{}()};
  std::mutex serving_mu;
  bool seen_serving = false;
  std::mutex settle_mu;
  bool settled = false;  // under settle_mu
  // options.max_message_bytes 0: the server's limit, from its ModelInfo (under limit_mu).
  std::mutex limit_mu;
  bool limit_known = false;
  int64_t server_limit = kDefaultMaxMessageBytes;
  int64_t server_max_pixels = 0;  // its max_frame_pixels, once a ModelInfo said (0: unknown)

  // Where the next stream (or call) goes: of the READY endpoints, the one with the fewest of
  // this client's streams (ties taken in turn), not `avoid` (where the last attempt failed)
  // while another is READY. Long-lived streams are balanced by count when they start; gRPC's
  // round_robin would count calls and, at start-up, put every stream on the first server to
  // become READY. nullptr when none is READY.
  Endpoint* Pick(const Endpoint* avoid = nullptr) {
    const size_t n = endpoints.size();
    const size_t first = static_cast<size_t>(rotation.fetch_add(1) % n);
    Endpoint* best = nullptr;
    Endpoint* fallback = nullptr;  // `avoid`, when it is the only one READY
    for (size_t k = 0; k < n; ++k) {
      Endpoint* e = endpoints[(first + k) % n].get();
      if (e->channel->GetState(true) != GRPC_CHANNEL_READY) continue;
      if (e == avoid && n > 1) {
        fallback = e;
        continue;
      }
      if (best == nullptr || e->streams.load() < best->streams.load()) best = e;
    }
    return best != nullptr ? best : fallback;
  }

  // Waits (in slices of 250 ms, `stop` checked between them) until Pick finds an endpoint.
  Endpoint* WaitForEndpoint(Clock::time_point deadline, const std::function<bool()>& stop,
                            const Endpoint* avoid = nullptr) {
    while (true) {
      if (Endpoint* e = Pick(avoid)) return e;
      if (stop && stop()) return nullptr;
      const auto now = Clock::now();
      if (now >= deadline) return nullptr;
      const auto slice = std::min<Clock::duration>(deadline - now, std::chrono::milliseconds(250));
      if (endpoints.size() == 1) {
        endpoints[0]->channel->WaitForStateChange(endpoints[0]->channel->GetState(true),
                                                  std::chrono::system_clock::now() + slice);
      } else {
        std::this_thread::sleep_for(std::min<Clock::duration>(slice, std::chrono::milliseconds(20)));
      }
    }
  }

  // Once, after the first SERVING: lets every other endpoint finish connecting (READY or
  // failed, at most `settle`), so that the first streams spread over all of them.
  void Settle(std::chrono::milliseconds settle) {
    const auto deadline = std::chrono::system_clock::now() + settle;
    for (auto& e : endpoints) {
      while (true) {
        grpc_connectivity_state st = e->channel->GetState(true);
        if (st == GRPC_CHANNEL_READY || st == GRPC_CHANNEL_TRANSIENT_FAILURE ||
            st == GRPC_CHANNEL_SHUTDOWN) {
          break;
        }
        if (!e->channel->WaitForStateChange(st, deadline)) return;
      }
    }
  }

  void Prepare(grpc::ClientContext* ctx, std::optional<std::chrono::milliseconds> timeout) const {
    ctx->set_wait_for_ready(true);
    if (timeout) ctx->set_deadline(std::chrono::system_clock::now() + *timeout);
    for (const auto& [key, value] : options.metadata) ctx->AddMetadata(key, value);
  }

  // Polls Check in slices of at most half a second, the endpoints in turn, so that `stop` (a
  // cancelled session) is noticed while servers are still unreachable. An endpoint whose
  // health-checked channel is READY is SERVING already.
  absl::Status WaitForServing(std::chrono::milliseconds timeout,
                              const std::function<bool()>& stop = nullptr) {
    const auto deadline = Clock::now() + timeout;
    std::string last;  // what the last check said, when it said something
    for (size_t turn = 0;; ++turn) {
      if (stop && stop()) return absl::CancelledError("the session was cancelled");
      if (Pick() != nullptr) return MarkServing();
      const auto left =
          std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now());
      if (left.count() <= 0) break;
      Endpoint& e = *endpoints[turn % endpoints.size()];
      grpc::ClientContext ctx;
      Prepare(&ctx, std::min(left, std::chrono::milliseconds(500)));
      grpc::health::v1::HealthCheckRequest req;
      req.set_service(kHealthServiceName);
      grpc::health::v1::HealthCheckResponse resp;
      grpc::Status st = e.health->Check(&ctx, req, &resp);
      if (st.ok() && resp.status() == grpc::health::v1::HealthCheckResponse::SERVING) {
        return MarkServing();
      }
      if (st.error_code() == grpc::StatusCode::UNIMPLEMENTED) return absl::OkStatus();
      if (st.error_code() == grpc::StatusCode::DEADLINE_EXCEEDED) continue;
      last = st.ok() ? "NOT_SERVING (still loading the model, or shutting down)"
                     : absl::StrCat(st.error_message());
      if (!Retriable(FromGrpc(st)) && !st.ok()) {
        return absl::Status(static_cast<absl::StatusCode>(st.error_code()),
                            absl::StrCat("server at ", options.targets, ": ", last));
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(200));
    }
    // Waiting for ready, the checks only ran out of time: one that fails fast says why the
    // connection is not up (refused, TLS on one side only, a name that does not resolve).
    if (last.empty()) last = WhyNotConnected();
    return absl::UnavailableError(absl::StrCat(
        "no sm4depth-server at ", options.targets, " was reachable and SERVING within ",
        timeout.count() / 1000.0, " s", last.empty() ? "" : absl::StrCat(" (", last, ")")));
  }

  // At most a second in all, only once the connect timeout has run out.
  std::string WhyNotConnected() {
    const auto deadline = std::chrono::system_clock::now() + std::chrono::seconds(1);
    for (auto& e : endpoints) {
      grpc::ClientContext ctx;
      for (const auto& [key, value] : options.metadata) ctx.AddMetadata(key, value);
      ctx.set_deadline(deadline);
      grpc::health::v1::HealthCheckRequest req;
      req.set_service(kHealthServiceName);
      grpc::health::v1::HealthCheckResponse resp;
      grpc::Status st = e->health->Check(&ctx, req, &resp);
      if (!st.ok() && st.error_code() != grpc::StatusCode::DEADLINE_EXCEEDED) {
        // How TLS on one side only, or a certificate this client cannot check, shows; each
        // with what to change, named as the caller names its settings.
        const ClientOptions::SettingNames& n = options.names;
        const bool tls = UsesTls(options) || options.credentials != nullptr;
        const std::string& why = st.error_message();
        if (!tls && absl::StrContains(why, "Socket closed")) {
          return absl::StrCat(why, "; a TLS server closes plain-text connections: give ",
                              n.tls_ca, " (or ", n.tls, " for the system's roots)");
        }
        if (tls && absl::StrContains(why, "wrong version number")) {
          return absl::StrCat(why, "; a plain-text server answers TLS like this: connect "
                                   "without ", n.tls, " and ", n.tls_ca);
        }
        // TRAP: in TLS 1.3 the client's handshake is done before the server checks the
        // client's certificate, so a server that requires one (mTLS) and refuses it only closes
        // the connection: "Socket closed", whether none was given or one of another CA. (The
        // server's log says which: "peer did not return a certificate", "certificate verify
        // failed".) So does a server whose own certificate cannot serve (a renewal that does
        // not match its key): it is named too, not to send a user after mTLS alone.
        if (tls && absl::StrContains(why, "Socket closed")) {
          if (options.tls.cert_file.empty()) {
            return absl::StrCat(why, "; a server that requires client certificates (mTLS) "
                                     "closes the connection like this when none is given: give ",
                                n.tls_cert, " and ", n.tls_key,
                                " (a server whose own certificate cannot serve does the same: "
                                "its log says which)");
          }
          return absl::StrCat(why, "; a server that requires client certificates (mTLS) "
                                   "closes the connection like this when it does not accept ",
                              n.tls_cert, " ", options.tls.cert_file,
                              ": it must be signed by the CA the server trusts for clients");
        }
        if (tls && absl::StrContains(why, "certificate verify failed")) {
          return absl::StrCat(
              why, "; the server's certificate is not signed by ",
              options.tls.ca_file.empty() ? "the system's roots: give " + n.tls_ca +
                                                " with the CA that signed it"
                                          : n.tls_ca + " " + options.tls.ca_file);
        }
        return why;
      }
    }
    return std::string();
  }

  absl::Status MarkServing() {
    std::lock_guard<std::mutex> lock(serving_mu);
    seen_serving = true;
    return absl::OkStatus();
  }

  // The limit this client's channels take (the same both ways).
  int64_t ChannelLimit() const {
    return options.max_message_bytes > 0 ? options.max_message_bytes
                                         : std::numeric_limits<int>::max();
  }

  // A server refused a frame over its limit (one of several servers that take less than the
  // one asked): later frames are checked against it.
  void LowerLimit(int64_t limit) {
    std::lock_guard<std::mutex> lock(limit_mu);
    if (limit < kMinMaxMessageBytes) return;
    server_limit = limit_known ? std::min(server_limit, limit) : limit;
    limit_known = true;
  }

  // From a ModelInfo: the limit its server takes (0 from a server that does not say).
  void LearnLimit(const v1::ModelInfo& info) {
    const uint64_t v = info.limits().max_message_bytes();
    std::lock_guard<std::mutex> lock(limit_mu);
    const uint64_t pixels = info.limits().max_frame_pixels();
    if (pixels > 0 && pixels < (uint64_t{1} << 62)) {
      server_max_pixels = server_max_pixels > 0
                              ? std::min(server_max_pixels, static_cast<int64_t>(pixels))
                              : static_cast<int64_t>(pixels);
    }
    if (limit_known) return;
    limit_known = true;
    if (v >= static_cast<uint64_t>(kMinMaxMessageBytes) &&
        v <= static_cast<uint64_t>(kMaxMaxMessageBytes)) {
      server_limit = static_cast<int64_t>(v);
    }
  }

  // The largest frame message to send: this client's limit when it has one, else the server's,
  // asked once (waiting for a SERVING server as a session does, `stop` checked). When it cannot
  // be asked: the default, and no new try for a connect timeout (each Send would wait again);
  // *unreachable says why when this call waited in vain (no server SERVING in time).
  int64_t MessageLimit(const std::function<bool()>& stop, absl::Status* unreachable = nullptr) {
    if (options.max_message_bytes > 0) return options.max_message_bytes;
    {
      std::lock_guard<std::mutex> lock(limit_mu);
      if (limit_known) return server_limit;
    }
    std::lock_guard<std::mutex> ask(ask_limit_mu);  // sessions starting together ask once
    {
      std::lock_guard<std::mutex> lock(limit_mu);
      if (limit_known) return server_limit;
      if (limit_failed_at && Clock::now() - *limit_failed_at < options.connect_timeout) {
        return kDefaultMaxMessageBytes;
      }
    }
    absl::Status serving = EnsureServing(stop);
    Endpoint* e =
        serving.ok() ? WaitForEndpoint(Clock::now() + options.connect_timeout, stop) : nullptr;
    if (serving.ok() && e == nullptr) {
      serving = absl::UnavailableError(absl::StrCat("no sm4depth-server at ", options.targets,
                                                    " was reachable and SERVING"));
    }
    if (e != nullptr) {
      grpc::ClientContext ctx;
      Prepare(&ctx, std::min(options.call_timeout, options.connect_timeout));
      v1::ModelInfo info;
      if (e->stub->GetModelInfo(&ctx, v1::GetModelInfoRequest(), &info).ok()) {
        LearnLimit(info);
        std::lock_guard<std::mutex> lock(limit_mu);
        return server_limit;
      }
    }
    std::lock_guard<std::mutex> lock(limit_mu);
    if (!(stop && stop())) {
      limit_failed_at = Clock::now();
      if (unreachable != nullptr && !serving.ok()) *unreachable = serving;
    }
    return kDefaultMaxMessageBytes;
  }
  std::mutex ask_limit_mu;
  std::optional<Clock::time_point> limit_failed_at;  // under limit_mu

  // Whether a frame may be sent: not over the server's pixel limit (raw pixels, once known) nor
  // over the message limit (asked of the server for frames over 1 MiB, as MessageLimit does;
  // *unreachable as there). The advice to send PNG was given for a 48 MP frame, which PNG then
  // took to the server's pixel limit.
  absl::Status CheckFrame(const v1::DepthRequest& request, const std::function<bool()>& stop,
                          absl::Status* unreachable) {
    const size_t bytes = request.ByteSizeLong();
    // No server takes less than 1 MiB: a frame within it needs no asking (and no wait).
    if (options.max_message_bytes == 0 && bytes <= static_cast<size_t>(kMinMaxMessageBytes)) {
      return absl::OkStatus();
    }
    const int64_t limit = MessageLimit(stop, unreachable);
    if (unreachable != nullptr && !unreachable->ok()) return *unreachable;
    int64_t max_pixels = 0;
    {
      std::lock_guard<std::mutex> lock(limit_mu);
      max_pixels = server_max_pixels;
    }
    if (request.has_raw() && max_pixels > 0) {
      const int64_t pixels = int64_t{request.raw().width()} * request.raw().height();
      if (pixels > max_pixels) {
        return absl::ResourceExhaustedError(absl::StrCat(
            "frame of ", request.raw().width(), "x", request.raw().height(), " = ", pixels,
            " pixels is over the server's ", max_pixels,
            "-pixel limit (raise --max-frame-pixels on the server, or send it smaller)"));
      }
    }
    if (bytes > static_cast<size_t>(limit)) {
      // PNG is advice for raw pixels only (it was given for frames sent as PNG already).
      const char* png = request.has_raw() ? "send it PNG-encoded, or " : "";
      if (options.max_message_bytes == 0) {
        return absl::ResourceExhaustedError(absl::StrCat(
            "frame message of ", bytes, " bytes is over the server's ", limit,
            "-byte message limit (", png, "raise --max-message-bytes on the server)"));
      }
      return absl::ResourceExhaustedError(absl::StrCat(
          "frame message of ", bytes, " bytes is over the ", limit, "-byte message limit (", png,
          "raise ", options.names.max_message_bytes, " here and on the server)"));
    }
    return absl::OkStatus();
  }

  // Before the first stream or call: a server is SERVING, and the others have had their chance
  // to connect (so that streams opened together at start-up spread over every server).
  absl::Status EnsureServing(const std::function<bool()>& stop = nullptr) {
    if (options.wait_for_serving) {
      bool seen = false;
      {
        std::lock_guard<std::mutex> lock(serving_mu);
        seen = seen_serving;
      }
      if (!seen) {
        if (absl::Status st = WaitForServing(options.connect_timeout, stop); !st.ok()) return st;
      }
    }
    std::lock_guard<std::mutex> settle_lock(settle_mu);  // sessions starting together wait once
    if (!settled && endpoints.size() > 1) {
      Settle(std::min<std::chrono::milliseconds>(options.connect_timeout,
                                                 std::chrono::milliseconds(2000)));
    }
    settled = true;
    return absl::OkStatus();
  }
};

namespace {

// "Received message larger than max (SIZE vs. LIMIT)", gRPC's words (1.51) for a message over
// the receiving side's limit.
bool ParseOverLimit(absl::string_view message, int64_t* size, int64_t* limit) {
  constexpr absl::string_view kPrefix = "Received message larger than max (";
  if (!absl::ConsumePrefix(&message, kPrefix)) return false;
  const size_t vs = message.find(" vs. ");
  const size_t close = message.find(')');
  if (vs == absl::string_view::npos || close == absl::string_view::npos || close < vs) return false;
  return absl::SimpleAtoi(message.substr(0, vs), size) &&
         absl::SimpleAtoi(message.substr(vs + 5, close - vs - 5), limit);
}

class RemoteSession final : public OrderedSession {
 public:
  RemoteSession(std::shared_ptr<DepthClient::Shared> client, SessionOptions options)
      : OrderedSession(std::move(options)), client_(std::move(client)) {
    driver_ = std::thread([this] { Drive(); });
  }
  ~RemoteSession() override {
    Cancel();
    // TRAP: a session failed outside its driver (CheckRequest, no server) is not cancelled
    // again, and the driver, waiting on this cv_, was never woken: the join hung (a frei0r
    // render without TLS against a TLS server never finished).
    cv_.notify_all();
    driver_.join();
  }

 private:
  struct AttemptOutcome {
    absl::Status status;
    bool progress = false;  // at least one frame answered
  };

  absl::Status CheckRequest(const v1::DepthRequest& request) override {
    // Stopped by a Cancel only: a session that failed (no server) still finds out, so that the
    // next frames are not held up asking again.
    absl::Status unreachable;
    absl::Status st = client_->CheckFrame(
        request,
        [this] {
          std::lock_guard<std::mutex> lock(mu_);
          return cancelled_;
        },
        &unreachable);
    // No server was SERVING for the connect timeout: the session ends now, as its stream would
    // once the frame was queued (the frame's status came after a second connect timeout).
    if (!unreachable.ok()) {
      Fail(unreachable);
      cv_.notify_all();  // the driver, waiting for frames, ends too
    }
    return st;
  }
  void OnFrameAdded(uint64_t, std::shared_ptr<const v1::DepthRequest>) override {
    cv_.notify_all();
  }
  void OnClosing() override { cv_.notify_all(); }
  void OnCancelled() override {
    {
      std::lock_guard<std::mutex> lock(ctx_mu_);
      if (ctx_) ctx_->TryCancel();
    }
    cv_.notify_all();
  }

  void Drive();
  AttemptOutcome RunAttempt(Clock::time_point connect_deadline);
  // The oldest unanswered frame whose message has `size` bytes is answered RESOURCE_EXHAUSTED:
  // over the server's `limit`. False when none has that size.
  bool FailOversizedFrame(int64_t size, int64_t limit);
  // Answers the oldest frame without an answer with `why` (false when there is none).
  bool FailFirstUnanswered(const absl::Status& why);

  std::shared_ptr<DepthClient::Shared> client_;
  std::condition_variable cv_;  // with mu_: frames to send, closing, cancelled, reader done
  std::mutex ctx_mu_;
  grpc::ClientContext* ctx_ = nullptr;  // the attempt's call, for Cancel
  const Endpoint* last_failed_ = nullptr;  // the driver's: where the last attempt broke
  std::thread driver_;
};

void RemoteSession::Drive() {
  int failures = 0;
  int attempts = 0;
  bool in_outage = false;  // since outage_since, no frame was answered
  Clock::time_point outage_since{};
  absl::Status last;
  absl::Status full;  // a server's "at its --max-streams" in this outage
  while (true) {
    {
      std::unique_lock<std::mutex> lock(mu_);
      cv_.wait(lock, [&] {
        return EndedLocked() || FirstUnansweredLocked() != slots_.end() || closing_;
      });
      if (EndedLocked()) return;
      if (FirstUnansweredLocked() == slots_.end()) return;  // closing, everything answered
    }
    if (attempts == 0) {
      absl::Status st = client_->EnsureServing([this] {
        std::lock_guard<std::mutex> lock(mu_);
        return EndedLocked();
      });
      if (!st.ok()) {
        Fail(st);  // no-op when cancelled
        return;
      }
    }
    const Clock::time_point connect_deadline =
        (in_outage ? outage_since : Clock::now()) + client_->options.connect_timeout;
    AttemptOutcome outcome = RunAttempt(connect_deadline);
    ++attempts;
    if (outcome.progress) {
      failures = 0;
      in_outage = false;
      full = absl::OkStatus();
    }
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (EndedLocked()) return;
    }
    if (outcome.status.ok()) continue;
    last = outcome.status;
    // A full server's refusal is kept for the message: the attempts after it may end otherwise
    // (a refused stream is sometimes CANCELLED on this side).
    if (ServerFull(last)) full = last;
    if (!Retriable(last) && !ServerFull(last)) {
      // gRPC's own words when a message is over the receiving side's limit: "Received message
      // larger than max (SIZE vs. LIMIT)". From the server's limit (a client whose own limit is
      // larger, or servers that take different limits): that frame alone fails and a new
      // stream carries the others. The whole session failed, and every frame with it.
      int64_t size = 0, limit = 0;
      if (absl::IsResourceExhausted(last) && ParseOverLimit(last.message(), &size, &limit) &&
          limit != client_->ChannelLimit() && FailOversizedFrame(size, limit)) {
        continue;
      }
      // An answer over this client's receive limit: not a refusal by the server (one run with
      // a larger --max-message-bytes sends such answers). The stream answers in order, so it
      // is the first unanswered frame's: that frame fails alone and a new stream carries the
      // others (the whole session failed, every frame with it).
      if (absl::IsResourceExhausted(last) &&
          absl::StartsWith(last.message(), "Received message larger than max") &&
          FailFirstUnanswered(absl::ResourceExhaustedError(absl::StrCat(
              "its answer from the server at ", client_->options.targets,
              " is over this client's message limit (", last.message(), "): raise this client's ",
              client_->options.names.max_message_bytes,
              " to the server's (or leave it unset: the server's is then used), or ask for "
              "FLOAT16 depth or the ALIGNED frame")))) {
        continue;
      }
      Fail(absl::Status(last.code(), absl::StrCat("server at ", client_->options.targets,
                                                  " refused the stream: ", last.message())));
      return;
    }
    if (!in_outage) {
      in_outage = true;
      outage_since = Clock::now();
    }
    // max_attempts attempts in all, the one that broke included (one more was made).
    if (++failures >= client_->options.retry.max_attempts ||
        Clock::now() >= outage_since + client_->options.connect_timeout +
                            client_->options.retry.max_backoff) {
      Fail(absl::UnavailableError(
          !full.ok()
              ? absl::StrCat("every server of ", client_->options.targets,
                             " stayed full through ", failures, " attempts (", full.message(),
                             ")")
              : absl::StrCat("lost the server at ", client_->options.targets,
                             " and could not resume after ", failures,
                             " attempts: ", Describe(last))));
      return;
    }
    std::unique_lock<std::mutex> lock(mu_);
    ++stats_.reconnects;
    cv_.wait_for(lock, Backoff(client_->options.retry, failures), [&] { return EndedLocked(); });
  }
}

bool RemoteSession::FailFirstUnanswered(const absl::Status& why) {
  uint64_t sequence = 0;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = FirstUnansweredLocked();
    if (it == slots_.end()) return false;
    sequence = it->first;
  }
  v1::DepthResponse response;
  response.set_frame_id(sequence);
  response.mutable_status()->set_code(static_cast<int>(why.code()));
  response.mutable_status()->set_message(std::string(why.message()));
  return Answer(sequence, std::move(response));
}

bool RemoteSession::FailOversizedFrame(int64_t size, int64_t limit) {
  uint64_t sequence = 0;
  bool raw = true;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = FirstUnansweredLocked();
    while (it != slots_.end() &&
           (it->second.result || static_cast<int64_t>(it->second.request->ByteSizeLong()) != size)) {
      ++it;
    }
    if (it == slots_.end()) return false;
    sequence = it->first;
    raw = it->second.request->has_raw();
  }
  const ClientOptions& o = client_->options;
  const std::string why =
      o.max_message_bytes > 0
          ? absl::StrCat("this client's ", o.names.max_message_bytes, " (", o.max_message_bytes,
                         ") is over the server's: leave it unset and the server's is used")
          : absl::StrCat("the servers of ", o.targets, " take different --max-message-bytes: "
                         "give them one");
  v1::DepthResponse response;
  response.set_frame_id(sequence);
  response.mutable_status()->set_code(static_cast<int>(grpc::StatusCode::RESOURCE_EXHAUSTED));
  response.mutable_status()->set_message(absl::StrCat(
      "frame message of ", size, " bytes is over the server's ", limit,
      "-byte message limit (", raw ? "send it PNG-encoded, or " : "",
      "raise --max-message-bytes on the server; ", why, ")"));
  client_->LowerLimit(limit);
  return Answer(sequence, std::move(response));
}

RemoteSession::AttemptOutcome RemoteSession::RunAttempt(Clock::time_point connect_deadline) {
  AttemptOutcome outcome;
  // Wait for an endpoint that can carry the stream: with client-side health checking a channel
  // is READY only while its server is SERVING.
  Endpoint* endpoint = client_->WaitForEndpoint(
      connect_deadline,
      [this] {
        std::lock_guard<std::mutex> lock(mu_);
        return EndedLocked();
      },
      last_failed_);
  if (endpoint == nullptr) {
    std::lock_guard<std::mutex> lock(mu_);
    if (!EndedLocked()) {
      outcome.status = absl::UnavailableError(
          absl::StrCat("no server at ", client_->options.targets, " is reachable and SERVING"));
    }
    return outcome;
  }
  endpoint->streams.fetch_add(1);
  struct Leave {
    Endpoint* e;
    ~Leave() { e->streams.fetch_sub(1); }
  } leave{endpoint};
  grpc::ClientContext ctx;
  client_->Prepare(&ctx, std::nullopt);  // a stream lives as long as its video: no deadline
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (EndedLocked()) return outcome;
  }
  {
    std::lock_guard<std::mutex> lock(ctx_mu_);
    ctx_ = &ctx;
  }
  std::unique_ptr<grpc::ClientReaderWriter<v1::DepthRequest, v1::DepthResponse>> stream =
      endpoint->stub->StreamDepth(&ctx);

  bool reader_done = false;  // guarded by mu_
  absl::Status reader_error;
  std::atomic<bool> progress{false};
  std::thread reader([&] {
    v1::DepthResponse response;
    while (stream->Read(&response)) {
      uint64_t expected = 0;
      bool have = false;
      {
        std::lock_guard<std::mutex> lock(mu_);
        auto it = FirstUnansweredLocked();
        if (it != slots_.end()) {
          expected = it->first;
          have = true;
        }
      }
      if (response.status().code() == static_cast<int>(grpc::StatusCode::UNAVAILABLE)) {
        // The server is draining (or not serving yet): it will refuse every later frame too.
        reader_error = absl::UnavailableError(
            absl::StrCat("the server stopped taking frames: ", response.status().message()));
        ctx.TryCancel();
        break;
      }
      if (have && response.frame_id() != expected) {
        // Nothing unanswered can be skipped: an answer out of order is a broken server.
        reader_error = absl::InternalError(
            absl::StrCat("the server answered frame ", response.frame_id(), " while frame ",
                         expected, " was the oldest without an answer"));
        ctx.TryCancel();
        break;
      }
      if (have) {
        // TRAP: not Answer(response.frame_id(), std::move(response)): the by-value argument may
        // be moved into before frame_id() is read.
        if (Answer(expected, std::move(response))) progress.store(true);
      }
      response.Clear();
    }
    while (stream->Read(&response)) {
    }  // after a cancel: until the stream says it is over
    {
      std::lock_guard<std::mutex> lock(mu_);
      reader_done = true;
    }
    cv_.notify_all();
  });

  // The writer: every unanswered frame, oldest first, then the new ones as they come.
  uint64_t next = 0;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = FirstUnansweredLocked();
    next = it == slots_.end() ? 0 : it->first;
  }
  bool writes_done = false;
  while (true) {
    std::shared_ptr<const v1::DepthRequest> request;
    bool finish_writes = false;
    {
      std::unique_lock<std::mutex> lock(mu_);
      cv_.wait(lock, [&] {
        return EndedLocked() || reader_done || FirstUnansweredLocked(next) != slots_.end() ||
               (closing_ && !writes_done);
      });
      if (EndedLocked() || reader_done) break;
      auto it = FirstUnansweredLocked(next);
      if (it != slots_.end()) {
        request = it->second.request;
        if (++it->second.attempts > 1) ++stats_.resent;
        next = it->first + 1;
      } else {
        finish_writes = true;
      }
    }
    if (request) {
      if (!stream->Write(*request)) break;  // the stream broke; Finish says why
      continue;
    }
    if (finish_writes) {
      stream->WritesDone();
      writes_done = true;
    }
  }
  {
    std::unique_lock<std::mutex> lock(mu_);
    if (!reader_done) {
      lock.unlock();
      ctx.TryCancel();
    }
  }
  reader.join();
  {
    std::lock_guard<std::mutex> lock(ctx_mu_);
    ctx_ = nullptr;
  }
  const grpc::Status finish = stream->Finish();
  outcome.progress = progress.load();
  if (!reader_error.ok()) {
    outcome.status = reader_error;
  } else if (!finish.ok()) {
    outcome.status = FromGrpc(finish, client_->options);
  } else {
    std::lock_guard<std::mutex> lock(mu_);
    if (!EndedLocked() && FirstUnansweredLocked() != slots_.end()) {
      outcome.status = absl::UnavailableError("the stream ended with frames unanswered");
    }
  }
  last_failed_ = outcome.status.ok() ? nullptr : endpoint;  // the next attempt goes elsewhere
  return outcome;
}

}  // namespace

void DropGrpcLogLinesUnlessAsked() {
  if (std::getenv("GRPC_VERBOSITY") == nullptr) gpr_set_log_function([](gpr_log_func_args*) {});
}

absl::StatusOr<std::unique_ptr<DepthClient>> DepthClient::Create(const ClientOptions& options) {
  auto targets = ChannelTargets(options.targets);
  if (!targets.ok()) return targets.status();
  if (options.max_message_bytes != 0 && (options.max_message_bytes < kMinMaxMessageBytes ||
                                         options.max_message_bytes > kMaxMaxMessageBytes)) {
    return absl::InvalidArgumentError(
        "max message bytes must be 0 (the server's) or between 1 MiB and 2 GiB");
  }
  auto shared = std::make_shared<Shared>();
  shared->options = options;
  grpc::ChannelArguments args;
  // 0: the server's limit, which it keeps itself (its answers are checked against it before
  // they are made); frames are checked against it in CheckRequest. The channel takes anything
  // protobuf can hold.
  const int channel_limit = static_cast<int>(shared->ChannelLimit());
  args.SetMaxReceiveMessageSize(channel_limit);
  args.SetMaxSendMessageSize(channel_limit);
  args.SetInt(GRPC_ARG_KEEPALIVE_TIME_MS, options.keepalive_time_ms);
  args.SetInt(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, options.keepalive_timeout_ms);
  args.SetInt(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
  args.SetInt(GRPC_ARG_HTTP2_MAX_PINGS_WITHOUT_DATA, 0);
  // Come back quickly when a server restarts (gRPC's default starts at 1 s and grows to 120 s).
  args.SetInt(GRPC_ARG_INITIAL_RECONNECT_BACKOFF_MS, 250);
  args.SetInt(GRPC_ARG_MIN_RECONNECT_BACKOFF_MS, 250);
  args.SetInt(GRPC_ARG_MAX_RECONNECT_BACKOFF_MS, 2000);
  // Client-side health checking (a server that drains turns NOT_SERVING before it stops taking
  // frames); round_robin, for a target that resolves to several servers.
  args.SetServiceConfigJSON(absl::StrCat(
      R"({"loadBalancingConfig":[{"round_robin":{}}],)",
      R"("healthCheckConfig":{"serviceName":")", kHealthServiceName, R"("}})"));
  auto credentials = ChannelCredentials(options);
  if (!credentials.ok()) return credentials.status();
  const bool tls = UsesTls(options);
  for (const ChannelTarget& target : *targets) {
    auto e = std::make_unique<Endpoint>();
    e->target = target.target;
    grpc::ChannelArguments endpoint_args = args;
    // The name the server's certificate is checked against: the one the user gave, not the
    // address it was resolved to here.
    const std::string& name = options.tls.server_name.empty() ? target.host : options.tls.server_name;
    if (tls && !name.empty()) endpoint_args.SetSslTargetNameOverride(name);
    e->channel = grpc::CreateCustomChannel(target.target, *credentials, endpoint_args);
    e->channel->GetState(true);  // start connecting now
    e->stub = v1::DepthService::NewStub(e->channel);
    e->health = grpc::health::v1::Health::NewStub(e->channel);
    shared->endpoints.push_back(std::move(e));
  }
  return std::unique_ptr<DepthClient>(new DepthClient(std::move(shared)));
}

DepthClient::DepthClient(std::shared_ptr<Shared> shared) : shared_(std::move(shared)) {}
DepthClient::~DepthClient() = default;

absl::Status DepthClient::WaitForServing(std::chrono::milliseconds timeout) {
  return shared_->WaitForServing(timeout);
}

absl::StatusOr<std::unique_ptr<DepthSession>> DepthClient::OpenSession(
    const SessionOptions& options) {
  if (options.window < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("session window must be at least 1, got ", options.window));
  }
  return std::unique_ptr<DepthSession>(new RemoteSession(shared_, options));
}

absl::StatusOr<DepthResult> DepthClient::Estimate(const DepthFrame& frame,
                                                  const FrameRequestOptions& options) {
  client_internal::FrameContext context;
  auto request = client_internal::BuildDepthRequest(frame, options, 0, &context);
  if (!request.ok()) return request.status();
  if (absl::Status st = shared_->EnsureServing(); !st.ok()) return st;
  // Checked as a session's Send checks it: a 144 MB frame was uploaded, for 7 s, and refused.
  if (absl::Status st = shared_->CheckFrame(*request, nullptr, nullptr); !st.ok()) return st;
  absl::Status last;
  const Endpoint* failed = nullptr;
  for (int attempt = 1;; ++attempt) {
    Endpoint* endpoint =
        shared_->WaitForEndpoint(Clock::now() + shared_->options.call_timeout, nullptr, failed);
    if (endpoint == nullptr) {
      return absl::UnavailableError(absl::StrCat("no server at ", shared_->options.targets,
                                                 " is reachable and SERVING"));
    }
    grpc::ClientContext ctx;
    shared_->Prepare(&ctx, shared_->options.call_timeout);
    v1::DepthResponse response;
    grpc::Status st = endpoint->stub->EstimateDepth(&ctx, *request, &response);
    failed = endpoint;
    if (st.ok() && response.status().code() != static_cast<int>(grpc::StatusCode::UNAVAILABLE)) {
      DepthResult r = client_internal::ResultFromResponse(std::move(response), context, attempt);
      if (!r.ok()) return r.status;
      return r;
    }
    last = st.ok() ? client_internal::FromFrameStatus(response.status())
                   : FromGrpc(st, shared_->options);
    const bool full = ServerFull(last);
    if ((!Retriable(last) && !full) || absl::IsDeadlineExceeded(last) ||
        attempt >= shared_->options.retry.max_attempts) {
      if (full) {
        return absl::UnavailableError(absl::StrCat("every server of ", shared_->options.targets,
                                                   " stayed full through ", attempt,
                                                   " attempts (", last.message(), ")"));
      }
      return absl::Status(last.code(), absl::StrCat("server at ", shared_->options.targets,
                                                    ": ", last.message()));
    }
    std::this_thread::sleep_for(Backoff(shared_->options.retry, attempt));
  }
}

absl::StatusOr<BackendInfo> DepthClient::Describe() {
  if (absl::Status st = shared_->EnsureServing(); !st.ok()) return st;
  Endpoint* endpoint =
      shared_->WaitForEndpoint(Clock::now() + shared_->options.call_timeout, nullptr);
  if (endpoint == nullptr) {
    return absl::UnavailableError(
        absl::StrCat("no server at ", shared_->options.targets, " is reachable and SERVING"));
  }
  grpc::ClientContext ctx;
  shared_->Prepare(&ctx, shared_->options.call_timeout);
  v1::ModelInfo info;
  grpc::Status st = endpoint->stub->GetModelInfo(&ctx, v1::GetModelInfoRequest(), &info);
  if (!st.ok()) {
    const absl::Status why = FromGrpc(st, shared_->options);
    return absl::Status(why.code(), absl::StrCat("server at ", shared_->options.targets, ": ",
                                                 why.message()));
  }
  shared_->LearnLimit(info);
  BackendInfo b;
  b.where = absl::StrCat("server ", shared_->options.targets);
  b.variant = info.variant();
  b.random_weights = info.random_weights();
  b.weights_source = info.weights_source();
  b.device = info.device();
  b.precision = info.precision();
  b.server_version = info.server_version();
  b.max_inflight_per_stream = static_cast<int>(info.limits().max_inflight_per_stream());
  b.max_batch_size = static_cast<int>(std::min<uint32_t>(info.max_batch_size(), 1 << 20));
  if (const uint64_t pixels = info.limits().max_frame_pixels(); pixels < (uint64_t{1} << 62)) {
    b.max_frame_pixels = static_cast<int64_t>(pixels);
  }
  b.range_domain_upper_bounds_m.assign(info.range_domain_upper_bounds_m().begin(),
                                       info.range_domain_upper_bounds_m().end());
  return b;
}

}  // namespace sm4depth
