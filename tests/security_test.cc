// TLS, mTLS, certificate rotation, bearer tokens, the plain-text rule and the connection and
// stream limits, against an in-process server with seeded tiny weights. Certificates come from
// scripts/make-dev-certs.sh (openssl), made fresh for each test.
#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/security/credentials.h>
#include <gtest/gtest.h>
#include <poll.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cstring>
#include <cstdio>
#include <future>
#include <thread>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "service_test_support.h"
#include "sm4depth/client.h"
#include "test_support.h"

namespace sm4depth::testing {
namespace {

using namespace std::chrono_literals;

// The client's Finish() returns as soon as the server sent its status; the server releases the
// stream's state in OnDone, a moment later on its own thread. So "nothing leaked" is polled for,
// never read once (CI caught a read-once check failing under load).
bool Released(server::DepthServer& server) {
  return WaitFor([&] { return NothingLeaked(server); }, 10s);
}

// A fresh CA with a server and a client certificate in DIR (scripts/make-dev-certs.sh).
std::string MakeCerts(const std::string& name) {
  const std::string dir = MakeTempDir(name);
  std::string out;
  EXPECT_EQ(RunCommand("bash " + std::string(SM4DEPTH_SOURCE_DIR) + "/scripts/make-dev-certs.sh " +
                           dir + " 2>&1",
                       &out),
            0)
      << out;
  return dir;
}

server::ServerOptions TlsOptions(const std::string& certs) {
  server::ServerOptions o = TestServerOptions();
  o.security.tls_cert = certs + "/server.pem";
  o.security.tls_key = certs + "/server.key";
  return o;
}

std::shared_ptr<grpc::Channel> TlsChannel(int port, const std::string& certs,
                                          const std::string& client_certs = "") {
  grpc::SslCredentialsOptions ssl;
  ssl.pem_root_certs = ReadFileBytes(certs + "/ca.pem");
  if (!client_certs.empty()) {
    ssl.pem_cert_chain = ReadFileBytes(client_certs + "/client.pem");
    ssl.pem_private_key = ReadFileBytes(client_certs + "/client.key");
  }
  grpc::ChannelArguments args;
  // A new connection per channel: certificate checks must not ride on a cached session.
  args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
  return grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(port),
                                   grpc::SslCredentials(ssl), args);
}

// GetModelInfo's status on the channel, with this authorization header (empty: none).
grpc::Status Info(const std::shared_ptr<grpc::Channel>& channel, const std::string& auth = "") {
  auto stub = v1::DepthService::NewStub(channel);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 5s);
  if (!auth.empty()) ctx.AddMetadata("authorization", auth);
  v1::GetModelInfoRequest req;
  v1::ModelInfo info;
  return stub->GetModelInfo(&ctx, req, &info);
}

// One frame through StreamDepth; the call's final status (and the frame's, when answered).
grpc::Status StreamOneFrame(const std::shared_ptr<grpc::Channel>& channel,
                            const std::string& auth = "", bool* answered = nullptr) {
  auto stub = v1::DepthService::NewStub(channel);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 30s);
  if (!auth.empty()) ctx.AddMetadata("authorization", auth);
  auto stream = stub->StreamDepth(&ctx);
  stream->Write(GoodRequest(1, SyntheticImage(96, 64, 1)));
  stream->WritesDone();
  v1::DepthResponse resp;
  bool got = false;
  while (stream->Read(&resp)) got = got || resp.status().code() == 0;
  if (answered) *answered = got;
  return stream->Finish();
}

grpc::Status Health(const std::shared_ptr<grpc::Channel>& channel) {
  auto stub = grpc::health::v1::Health::NewStub(channel);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 5s);
  grpc::health::v1::HealthCheckRequest req;
  req.set_service("sm4depth.v1.DepthService");
  grpc::health::v1::HealthCheckResponse resp;
  grpc::Status st = stub->Check(&ctx, req, &resp);
  if (st.ok() && resp.status() != grpc::health::v1::HealthCheckResponse::SERVING) {
    return grpc::Status(grpc::StatusCode::UNAVAILABLE, "not SERVING");
  }
  return st;
}

// A call to any method by name (reflection here), with raw bytes: its status.
grpc::Status GenericCall(const std::shared_ptr<grpc::Channel>& channel, const std::string& method,
                         const std::string& auth) {
  grpc::GenericStub stub(channel);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + 5s);
  if (!auth.empty()) ctx.AddMetadata("authorization", auth);
  grpc::Slice slice("", 0);
  grpc::ByteBuffer request(&slice, 1), response;
  std::promise<grpc::Status> done;
  stub.UnaryCall(&ctx, method, grpc::StubOptions(), &request, &response,
                 [&done](grpc::Status s) { done.set_value(s); });
  return done.get_future().get();
}

TEST(Security, PlainTextOnlyOnLoopbackOrWithInsecureAndTokensOnlyWithTls) {
  const std::string certs = MakeCerts("sec-rules");
  server::ServerOptions o = TestServerOptions();
  o.listen = "0.0.0.0:0";
  auto refused = server::DepthServer::Start(o);
  ASSERT_FALSE(refused.ok());
  EXPECT_TRUE(absl::StrContains(refused.status().message(), "--insecure")) << refused.status();
  o.security.insecure = true;
  auto insecure = server::DepthServer::Start(o);
  ASSERT_TRUE(insecure.ok()) << insecure.status();
  (*insecure)->Shutdown();

  server::ServerOptions t = TestServerOptions();
  t.security.auth_token_file = certs + "/ca.pem";
  EXPECT_TRUE(absl::StrContains(server::DepthServer::Start(t).status().message(), "needs TLS"));
  t = TestServerOptions();
  t.security.tls_cert = certs + "/server.pem";
  EXPECT_TRUE(absl::StrContains(server::DepthServer::Start(t).status().message(), "go together"));
  t = TestServerOptions();
  t.security.tls_client_ca = certs + "/ca.pem";
  EXPECT_TRUE(absl::StrContains(server::DepthServer::Start(t).status().message(), "needs TLS"));
  t = TlsOptions(certs);
  std::swap(t.security.tls_cert, t.security.tls_key);
  EXPECT_TRUE(absl::StrContains(server::DepthServer::Start(t).status().message(), "swapped"));
  t = TlsOptions(certs);
  t.security.tls_cert = certs + "/missing.pem";
  EXPECT_EQ(server::DepthServer::Start(t).status().message(),
            "cannot read --tls-cert " + certs + "/missing.pem: No such file or directory");
  t = TlsOptions(certs);
  t.security.tls_cert = certs;  // a directory
  EXPECT_EQ(server::DepthServer::Start(t).status().message(),
            "cannot read --tls-cert " + certs + ": Is a directory");
  // A key of another pair, or PEM whose body is corrupt, is refused at start-up: gRPC only
  // logged "Invalid private key", failed every handshake, and health and /healthz said SERVING.
  t = TlsOptions(certs);
  t.security.tls_key = certs + "/client.key";
  EXPECT_EQ(server::DepthServer::Start(t).status().message(),
            "--tls-key " + certs + "/client.key is not the private key of the certificate in "
            "--tls-cert " + certs + "/server.pem (from another pair, or an older one?)");
  std::string corrupt = ReadFileBytes(certs + "/server.key");
  corrupt[corrupt.size() / 2] = corrupt[corrupt.size() / 2] == 'A' ? 'B' : 'A';
  corrupt.insert(corrupt.size() / 2, "!!");
  WriteFileBytes(certs + "/corrupt.key", corrupt);
  t = TlsOptions(certs);
  t.security.tls_key = certs + "/corrupt.key";
  EXPECT_TRUE(absl::StrContains(server::DepthServer::Start(t).status().message(),
                                "--tls-key " + certs + "/corrupt.key: its private key does not "
                                "parse ("))
      << server::DepthServer::Start(t).status();
  corrupt = ReadFileBytes(certs + "/server.pem");
  corrupt.insert(corrupt.size() / 2, "!!");
  WriteFileBytes(certs + "/corrupt.pem", corrupt);
  for (const char* which : {"cert", "client-ca"}) {
    t = TlsOptions(certs);
    (std::string(which) == "cert" ? t.security.tls_cert : t.security.tls_client_ca) =
        certs + "/corrupt.pem";
    EXPECT_TRUE(absl::StrContains(server::DepthServer::Start(t).status().message(),
                                  certs + "/corrupt.pem: its PEM certificate does not parse ("))
        << which << ": " << server::DepthServer::Start(t).status();
  }
  // The client library's --tls-cert and --tls-key, the same way, at once (it waited out its
  // connect timeout and said "empty address list").
  ClientOptions co;
  co.targets = "127.0.0.1:1";
  co.tls.ca_file = certs + "/ca.pem";
  co.tls.cert_file = certs + "/client.pem";
  co.tls.key_file = certs + "/server.key";
  auto mismatched = DepthClient::Create(co);
  ASSERT_FALSE(mismatched.ok());
  EXPECT_TRUE(absl::StrContains(mismatched.status().message(), "is not the private key of"))
      << mismatched.status();

  EXPECT_TRUE(server::IsLoopbackListenAddress("127.0.0.1:50051"));
  EXPECT_TRUE(server::IsLoopbackListenAddress("[::1]:50051"));
  EXPECT_TRUE(server::IsLoopbackListenAddress("localhost:1"));
  EXPECT_FALSE(server::IsLoopbackListenAddress("0.0.0.0:50051"));
  EXPECT_FALSE(server::IsLoopbackListenAddress("[::]:50051"));
  EXPECT_FALSE(server::IsLoopbackListenAddress("10.1.2.3:50051"));
  EXPECT_TRUE(server::IsLoopbackListenAddress("127.1.2.3:50051"));
  EXPECT_TRUE(server::IsLoopbackListenAddress("[0:0:0:0:0:0:0:1]:50051"));
  // A name that only starts like a loopback address is a name, wherever it points.
  EXPECT_FALSE(server::IsLoopbackListenAddress("127.attacker.example:50051"));
  EXPECT_FALSE(server::IsLoopbackListenAddress("127.0.0.1.nip.io:50051"));
}

TEST(Security, ATlsServerRefusesAPlainTextClientAndServesATlsOne) {
  const std::string certs = MakeCerts("sec-tls");
  auto server = StartTestServer(TlsOptions(certs));
  ASSERT_NE(server, nullptr);
  EXPECT_FALSE(Info(Channel(server->port())).ok());
  EXPECT_FALSE(Health(Channel(server->port())).ok());
  EXPECT_TRUE(Info(TlsChannel(server->port(), certs)).ok());
  bool answered = false;
  EXPECT_TRUE(StreamOneFrame(TlsChannel(server->port(), certs), "", &answered).ok());
  EXPECT_TRUE(answered);
  // A client trusting another CA refuses the server.
  const std::string other = MakeCerts("sec-tls-other");
  EXPECT_FALSE(Info(TlsChannel(server->port(), other)).ok());

  // The client library: --tls-ca works; without it the server is never reached.
  ClientOptions co;
  co.targets = "127.0.0.1:" + std::to_string(server->port());
  co.connect_timeout = 1500ms;
  co.tls.ca_file = certs + "/ca.pem";
  auto client = DepthClient::Create(co);
  ASSERT_TRUE(client.ok()) << client.status();
  EXPECT_TRUE((*client)->Describe().ok());
  co.tls = {};
  auto plain = DepthClient::Create(co);
  ASSERT_TRUE(plain.ok());
  absl::Status refused = (*plain)->WaitForServing(1500ms);
  EXPECT_FALSE(refused.ok());
  // It says why, and what to change.
  EXPECT_TRUE(absl::StrContains(refused.message(),
                                "a TLS server closes plain-text connections: give --tls-ca"))
      << refused;

  // The CLI: the same, on one line, without gRPC's own log lines (one per reconnection).
  const std::string cli = testing::BinaryDir() + "/sm4depth health --timeout 2 ";
  std::string out;
  EXPECT_EQ(RunCommand(cli + co.targets + " 2>&1", &out), 1) << out;
  EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 1) << out;
  EXPECT_TRUE(absl::StrContains(out, "give --tls-ca")) << out;
  auto plain_server = StartTestServer(TestServerOptions());
  ASSERT_NE(plain_server, nullptr);
  out.clear();
  EXPECT_EQ(RunCommand(cli + "127.0.0.1:" + std::to_string(plain_server->port()) + " --tls-ca " +
                           certs + "/ca.pem 2>&1",
                       &out),
            1)
      << out;
  EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 1) << out;
  EXPECT_TRUE(absl::StrContains(out, "wrong version number; a plain-text server answers TLS"))
      << out;
  // A certificate the client cannot check: it says which roots it tried.
  out.clear();
  EXPECT_EQ(RunCommand(cli + co.targets + " --tls 2>&1", &out), 1) << out;
  EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 1) << out;
  EXPECT_TRUE(absl::StrContains(out, "certificate verify failed; the server's certificate is "
                                     "not signed by the system's roots: give --tls-ca with the "
                                     "CA that signed it"))
      << out;
  out.clear();
  EXPECT_EQ(RunCommand(cli + co.targets + " --tls-ca " + other + "/ca.pem 2>&1", &out), 1) << out;
  EXPECT_TRUE(absl::StrContains(
      out, "the server's certificate is not signed by --tls-ca " + other + "/ca.pem"))
      << out;
  EXPECT_TRUE(Released(*server));
}

TEST(Security, MtlsRequiresAClientCertificateFromItsCa) {
  const std::string certs = MakeCerts("sec-mtls");
  const std::string other = MakeCerts("sec-mtls-other");
  server::ServerOptions o = TlsOptions(certs);
  o.security.tls_client_ca = certs + "/ca.pem";
  auto server = StartTestServer(o);
  ASSERT_NE(server, nullptr);
  const int port = server->port();
  EXPECT_FALSE(Info(TlsChannel(port, certs)).ok()) << "no client certificate";
  EXPECT_FALSE(Info(TlsChannel(port, certs, other)).ok()) << "a certificate of another CA";
  EXPECT_FALSE(Health(TlsChannel(port, certs, other)).ok());
  EXPECT_TRUE(Info(TlsChannel(port, certs, certs)).ok());
  bool answered = false;
  EXPECT_TRUE(StreamOneFrame(TlsChannel(port, certs, certs), "", &answered).ok());
  EXPECT_TRUE(answered);

  ClientOptions co;
  co.targets = "127.0.0.1:" + std::to_string(port);
  co.connect_timeout = 1500ms;
  co.tls.ca_file = certs + "/ca.pem";
  co.tls.cert_file = certs + "/client.pem";
  co.tls.key_file = certs + "/client.key";
  auto client = DepthClient::Create(co);
  ASSERT_TRUE(client.ok()) << client.status();
  EXPECT_TRUE((*client)->Describe().ok());
  co.tls.key_file.clear();
  EXPECT_TRUE(absl::StrContains(DepthClient::Create(co).status().message(), "go together"));

  // Refused, the client hears only "Socket closed" (TLS 1.3); it says what to change.
  const std::string cli = testing::BinaryDir() + "/sm4depth health --timeout 2 " + co.targets +
                          " --tls-ca " + certs + "/ca.pem";
  std::string out;
  EXPECT_EQ(RunCommand(cli + " 2>&1", &out), 1) << out;
  EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 1) << out;
  EXPECT_TRUE(absl::StrContains(out, "Socket closed; a server that requires client certificates "
                                     "(mTLS) closes the connection like this when none is "
                                     "given: give --tls-cert and --tls-key (a server whose own "
                                     "certificate cannot serve does the same: its log says "
                                     "which))"))
      << out;
  out.clear();
  EXPECT_EQ(RunCommand(cli + " --tls-cert " + other + "/client.pem --tls-key " + other +
                           "/client.key 2>&1",
                       &out),
            1)
      << out;
  EXPECT_TRUE(absl::StrContains(out, "when it does not accept --tls-cert " + other +
                                     "/client.pem: it must be signed by the CA the server "
                                     "trusts for clients)"))
      << out;
}

// TLS from a copy of `certs`' server pair in `served`, looked at every second.
server::ServerOptions RenewableTls(const std::string& certs, const std::string& served) {
  WriteFileBytes(served + "/server.pem", ReadFileBytes(certs + "/server.pem"));
  WriteFileBytes(served + "/server.key", ReadFileBytes(certs + "/server.key"));
  server::ServerOptions o = TestServerOptions();
  o.security.tls_cert = served + "/server.pem";
  o.security.tls_key = served + "/server.key";
  o.security.tls_reload_interval_s = 1;
  return o;
}

TEST(Security, ARenewedCertificateIsServedWithoutARestart) {
  const std::string certs = MakeCerts("sec-rotate");
  const std::string renewed = MakeCerts("sec-rotate-new");  // another CA: tells them apart
  const std::string served = MakeTempDir("sec-rotate-served");
  auto server = StartTestServer(RenewableTls(certs, served));
  ASSERT_NE(server, nullptr);
  const int port = server->port();
  ASSERT_TRUE(Info(TlsChannel(port, certs)).ok());
  EXPECT_FALSE(Info(TlsChannel(port, renewed)).ok());

  // As a Secret's volume swaps them: both files renamed into place.
  WriteFileBytes(served + "/server.key.new", ReadFileBytes(renewed + "/server.key"));
  WriteFileBytes(served + "/server.pem.new", ReadFileBytes(renewed + "/server.pem"));
  ASSERT_EQ(std::rename((served + "/server.key.new").c_str(), (served + "/server.key").c_str()), 0);
  ASSERT_EQ(std::rename((served + "/server.pem.new").c_str(), (served + "/server.pem").c_str()), 0);
  EXPECT_TRUE(WaitFor([&] { return Info(TlsChannel(port, renewed)).ok(); }, 10s))
      << "the renewed certificate was not served within 10 s";
  EXPECT_FALSE(Info(TlsChannel(port, certs)).ok()) << "the old certificate is still served";
}

// Tried as an operator would: a renewal that put a certificate of another key in place (or
// garbage) made every new handshake fail, while health and /healthz, the probe SECURITY.md
// gives for TLS, stayed SERVING. Now the server is NOT_SERVING while its files do not form a
// pair, and SERVING again once they do.
TEST(Security, ARenewalThatCannotServeIsNotServingUntilMended) {
  const std::string certs = MakeCerts("sec-bad-renewal");
  const std::string other = MakeCerts("sec-bad-renewal-other");
  const std::string served = MakeTempDir("sec-bad-renewal-served");
  auto server = StartTestServer(RenewableTls(certs, served));
  ASSERT_NE(server, nullptr);
  const int metrics = server->metrics_port();
  auto healthz = [&] {
    int code = 0;
    HttpGet(metrics, "/healthz", &code);
    return code;
  };
  ASSERT_EQ(healthz(), 200);
  auto put = [&](const std::string& from) {
    WriteFileBytes(served + "/server.pem.new", ReadFileBytes(from + "/server.pem"));
    ASSERT_EQ(
        std::rename((served + "/server.pem.new").c_str(), (served + "/server.pem").c_str()), 0);
  };
  put(other);  // another pair's certificate over this key
  EXPECT_TRUE(WaitFor([&] { return healthz() == 503; }, 10s))
      << "still SERVING with a certificate that is not the key's";
  put(certs);
  EXPECT_TRUE(WaitFor([&] { return healthz() == 200; }, 10s)) << "not SERVING once mended";
  EXPECT_TRUE(WaitFor([&] { return Info(TlsChannel(server->port(), certs)).ok(); }, 10s));
  WriteFileBytes(served + "/server.pem", "not a certificate");
  EXPECT_TRUE(WaitFor([&] { return healthz() == 503; }, 10s)) << "SERVING with garbage";
}

TEST(Security, TokensAreRequiredByEveryCallButHealth) {
  const std::string certs = MakeCerts("sec-tokens");
  const std::string dir = MakeTempDir("sec-token-files");
  WriteFileBytes(dir + "/tokens", "# studio clients\nalpha-0123456789abcdef0123\n\nbeta-0123456789abcdef01234\n");
  WriteFileBytes(dir + "/other-server", "gamma-0123456789abcdef0123\n");
  server::ServerOptions o = TlsOptions(certs);
  o.security.auth_token_file = dir + "/tokens";
  o.reflection = true;
  auto server = StartTestServer(o);
  ASSERT_NE(server, nullptr);
  auto channel = TlsChannel(server->port(), certs);

  for (const std::string& auth :
       {std::string(), std::string("Bearer wrong-0123456789abcdef012"),
        std::string("Bearer gamma-0123456789abcdef0123"),  // another server's token
        std::string("alpha-0123456789abcdef0123"),         // no "Bearer "
        std::string("Bearer alpha-0123456789abcdef012")}) {  // one character short
    SCOPED_TRACE(auth);
    EXPECT_EQ(Info(channel, auth).error_code(), grpc::StatusCode::UNAUTHENTICATED);
    EXPECT_EQ(StreamOneFrame(channel, auth).error_code(), grpc::StatusCode::UNAUTHENTICATED);
    EXPECT_EQ(GenericCall(channel, "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
                          auth)
                  .error_code(),
              grpc::StatusCode::UNAUTHENTICATED);
  }
  EXPECT_TRUE(Health(channel).ok()) << "health answers without a token";
  EXPECT_TRUE(Info(channel, "Bearer alpha-0123456789abcdef0123").ok());
  bool answered = false;
  EXPECT_TRUE(StreamOneFrame(channel, "Bearer beta-0123456789abcdef01234", &answered).ok());
  EXPECT_TRUE(answered);
  EXPECT_NE(GenericCall(channel, "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
                        "Bearer alpha-0123456789abcdef0123")
                .error_code(),
            grpc::StatusCode::UNAUTHENTICATED);

  // The client library: --token-file.
  ClientOptions co;
  co.targets = "127.0.0.1:" + std::to_string(server->port());
  co.connect_timeout = 3s;
  co.tls.ca_file = certs + "/ca.pem";
  co.token_file = dir + "/other-server";
  auto wrong = DepthClient::Create(co);
  ASSERT_TRUE(wrong.ok()) << wrong.status();
  EXPECT_EQ((*wrong)->Describe().status().code(), absl::StatusCode::kUnauthenticated);
  WriteFileBytes(dir + "/mine", "alpha-0123456789abcdef0123\n");
  co.token_file = dir + "/mine";
  auto right = DepthClient::Create(co);
  ASSERT_TRUE(right.ok()) << right.status();
  EXPECT_TRUE((*right)->Describe().ok());
  co.tls = {};
  EXPECT_TRUE(absl::StrContains(DepthClient::Create(co).status().message(), "needs TLS"));

  // Tokens rotate without a restart: the file is re-read when it changes.
  WriteFileBytes(dir + "/tokens.new", "gamma-0123456789abcdef0123\n");
  ASSERT_EQ(std::rename((dir + "/tokens.new").c_str(), (dir + "/tokens").c_str()), 0);
  EXPECT_TRUE(WaitFor([&] { return Info(channel, "Bearer gamma-0123456789abcdef0123").ok(); }, 5s));
  EXPECT_EQ(Info(channel, "Bearer alpha-0123456789abcdef0123").error_code(),
            grpc::StatusCode::UNAUTHENTICATED);
  EXPECT_TRUE(Released(*server));
}

// ---- Limits --------------------------------------------------------------------------------

TEST(Limits, AStreamOverMaxStreamsIsRefusedAndItsPlaceComesBack) {
  server::ServerOptions o = TestServerOptions();
  o.max_streams = 1;
  auto server = StartTestServer(o);
  ASSERT_NE(server, nullptr);
  auto stub = v1::DepthService::NewStub(Channel(server->port()));
  grpc::ClientContext first_ctx;
  auto first = stub->StreamDepth(&first_ctx);
  ASSERT_TRUE(first->Write(GoodRequest(1, SyntheticImage(96, 64, 1))));
  v1::DepthResponse resp;
  ASSERT_TRUE(first->Read(&resp));  // open and served
  grpc::Status second = StreamOneFrame(Channel(server->port()));
  EXPECT_EQ(second.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_EQ(second.error_message(),
            "this server already has 1 stream open, its --max-streams; try another server or "
            "later");
  first->WritesDone();
  EXPECT_TRUE(first->Finish().ok());
  bool answered = false;
  EXPECT_TRUE(WaitFor([&] { return StreamOneFrame(Channel(server->port()), "", &answered).ok(); },
                      5s));
  EXPECT_TRUE(answered);
  EXPECT_GE(ScrapeMetrics(server->metrics_port())["sm4depth_streams_refused_total"], 1);
  // A unary call takes a place too (uncounted, held unary frames piled up without bound).
  // The place of the last stream comes back when the server has released it: retried.
  std::unique_ptr<grpc::ClientContext> held_ctx;
  std::unique_ptr<grpc::ClientReaderWriter<v1::DepthRequest, v1::DepthResponse>> held;
  ASSERT_TRUE(WaitFor(
      [&] {
        held_ctx = std::make_unique<grpc::ClientContext>();
        held = stub->StreamDepth(held_ctx.get());
        held->Write(GoodRequest(2, SyntheticImage(96, 64, 2)));
        if (held->Read(&resp)) return true;
        held->Finish();
        return false;
      },
      5s));
  grpc::ClientContext unary_ctx;
  grpc::Status unary =
      stub->EstimateDepth(&unary_ctx, GoodRequest(3, SyntheticImage(96, 64, 3)), &resp);
  EXPECT_EQ(unary.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << unary.error_message();
  EXPECT_NE(unary.error_message().find("its --max-streams"), std::string::npos);
  held->WritesDone();
  EXPECT_TRUE(held->Finish().ok());
  EXPECT_TRUE(WaitFor(
      [&] {
        grpc::ClientContext ctx;
        return stub->EstimateDepth(&ctx, GoodRequest(4, SyntheticImage(96, 64, 4)), &resp).ok();
      },
      5s));
  EXPECT_TRUE(Released(*server));
}

// Through the client library, a full server (at its --max-streams) is not the end of a run:
// another server of the list takes the stream, and with none free the client waits out its
// connect timeout and says every server stayed full (UNAVAILABLE: exit 1, not a bad input).
// A run whose pick was the full server failed at once (exit 2) while the other was idle.
TEST(Limits, AFullServerOfAListIsPassedOverAndAllFullIsUnavailable) {
  server::ServerOptions o = TestServerOptions();
  o.max_streams = 1;
  auto full = StartTestServer(o);
  auto idle = StartTestServer(TestServerOptions());
  ASSERT_NE(full, nullptr);
  ASSERT_NE(idle, nullptr);
  auto stub = v1::DepthService::NewStub(Channel(full->port()));
  grpc::ClientContext held_ctx;
  auto held = stub->StreamDepth(&held_ctx);  // holds the full server's one place
  ASSERT_TRUE(held->Write(GoodRequest(1, SyntheticImage(96, 64, 1))));
  v1::DepthResponse resp;
  ASSERT_TRUE(held->Read(&resp));
  const std::string a = "127.0.0.1:" + std::to_string(full->port());
  const std::string b = "127.0.0.1:" + std::to_string(idle->port());
  auto run_one = [](const std::string& targets, std::chrono::milliseconds timeout) {
    ClientOptions co;
    co.targets = targets;
    co.connect_timeout = timeout;
    auto client = DepthClient::Create(co);
    if (!client.ok()) return client.status();
    DepthFrame f;
    f.image = SyntheticImage(96, 64, 2);
    f.intrinsics = Intrinsics(90, 90);
    // A session, as the CLI's commands use, and the one-frame call.
    std::mutex mu;
    std::vector<DepthResult> got;
    SessionOptions so;
    so.on_result = [&](DepthResult r) {
      std::lock_guard<std::mutex> lock(mu);
      got.push_back(std::move(r));
    };
    auto session = (*client)->OpenSession(so);
    if (!session.ok()) return session.status();
    if (auto sent = (*session)->Send(f); !sent.ok()) return sent.status();
    if (absl::Status st = (*session)->Close(); !st.ok()) return st;
    if (got.size() != 1 || !got[0].ok()) return absl::InternalError("no depth from the session");
    return (*client)->Estimate(f).status();
  };
  // Eight separate clients (their first picks are at random): every one is answered.
  for (int i = 0; i < 8; ++i) {
    absl::Status st = run_one(a + "," + b, 10s);
    EXPECT_TRUE(st.ok()) << i << ": " << st;
  }
  EXPECT_GE(ScrapeMetrics(idle->metrics_port())["sm4depth_frames_total{status=\"ok\"}"], 16);
  absl::Status none = run_one(a, 1500ms);
  EXPECT_TRUE(absl::IsUnavailable(none)) << none;
  EXPECT_TRUE(absl::StrContains(none.message(), "stayed full")) << none;
  EXPECT_TRUE(absl::StrContains(none.message(), "its --max-streams")) << none;
  held->WritesDone();
  EXPECT_TRUE(held->Finish().ok());
}

TEST(Limits, StreamsOverThePerConnectionLimitWaitForAPlace) {
  server::ServerOptions o = TestServerOptions();
  o.max_streams_per_connection = 1;
  auto server = StartTestServer(o);
  ASSERT_NE(server, nullptr);
  auto channel = Channel(server->port());
  auto stub = v1::DepthService::NewStub(channel);
  grpc::ClientContext first_ctx;
  auto first = stub->StreamDepth(&first_ctx);
  ASSERT_TRUE(first->Write(GoodRequest(1, SyntheticImage(96, 64, 1))));
  v1::DepthResponse resp;
  ASSERT_TRUE(first->Read(&resp));
  // The second stream on the same connection is not started while the first is open.
  auto second = std::async(std::launch::async, [&] { return StreamOneFrame(channel); });
  EXPECT_EQ(second.wait_for(1500ms), std::future_status::timeout);
  EXPECT_EQ(ScrapeMetrics(server->metrics_port())["sm4depth_streams_active"], 1);
  first->WritesDone();
  EXPECT_TRUE(first->Finish().ok());
  ASSERT_EQ(second.wait_for(20s), std::future_status::ready);
  EXPECT_TRUE(second.get().ok());
}

TEST(Limits, AConnectionThatNeverFinishesItsHandshakeIsClosed) {
  const std::string certs = MakeCerts("sec-handshake");
  server::ServerOptions o = TlsOptions(certs);
  o.handshake_timeout_ms = 500;
  auto server = StartTestServer(o);
  ASSERT_NE(server, nullptr);
  const int fd = ConnectLoopback(server->port());  // sends nothing
  ASSERT_GE(fd, 0);
  const auto t0 = std::chrono::steady_clock::now();
  pollfd p{fd, POLLIN, 0};
  char byte;
  bool closed = false;
  while (std::chrono::steady_clock::now() - t0 < 10s) {
    if (::poll(&p, 1, 100) > 0 && ::recv(fd, &byte, 1, 0) <= 0) {
      closed = true;
      break;
    }
  }
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  ::close(fd);
  EXPECT_TRUE(closed) << "still open after 10 s";
  EXPECT_LT(seconds, 3.0);
  EXPECT_TRUE(Info(TlsChannel(server->port(), certs)).ok());
}

TEST(Listen, AddressesAreCheckedBeforeAnythingListens) {
  auto parsed = server::ParseListenAddress("--listen", "0.0.0.0:50051");
  ASSERT_TRUE(parsed.ok());
  EXPECT_EQ(parsed->host, "0.0.0.0");
  EXPECT_EQ(parsed->port, 50051);
  parsed = server::ParseListenAddress("--listen", "[::1]:0");
  ASSERT_TRUE(parsed.ok());
  EXPECT_EQ(parsed->host, "::1");
  EXPECT_EQ(parsed->port, 0);
  EXPECT_EQ(server::ParseListenAddress("--listen", "ipv4:127.0.0.1:9090")->port, 9090);
  EXPECT_TRUE(server::ParseListenAddress("--listen", "unix:/tmp/sm4depth.sock")->unix_socket);
  // gRPC itself would listen on 99999 - 65536 = 34463 without a word.
  for (const char* bad : {"127.0.0.1:99999", "127.0.0.1", "[::1]", "host:50051x", "host:-1", ""}) {
    auto port = server::ParseListenAddress("--listen", bad);
    ASSERT_FALSE(port.ok()) << bad;
    EXPECT_EQ(port.status().message(),
              absl::StrCat("--listen must be HOST:PORT with a port in 0..65535 (0: any free "
                           "port), got '", bad, "'"));
  }
  server::ServerOptions o = TestServerOptions();
  o.listen = "127.0.0.1:70000";
  auto started = server::DepthServer::Start(o);
  ASSERT_FALSE(started.ok());
  EXPECT_TRUE(absl::StrContains(started.status().message(), "--listen must be HOST:PORT"));
  o = TestServerOptions();
  o.metrics_listen = "nonsense";
  started = server::DepthServer::Start(o);
  ASSERT_FALSE(started.ok());
  EXPECT_TRUE(absl::StrContains(started.status().message(), "--metrics-listen must be HOST:PORT"));
}

// gRPC binds with SO_REUSEPORT unless told not to: a second server on a port in use would
// start, and the kernel would hand it half the new connections.
TEST(Listen, ASecondServerOnAPortInUseIsRefusedAndSaysWhy) {
  auto first = StartTestServer(TestServerOptions());
  ASSERT_NE(first, nullptr);
  server::ServerOptions o = TestServerOptions();
  o.listen = absl::StrCat("127.0.0.1:", first->port());
  auto second = server::DepthServer::Start(o);
  ASSERT_FALSE(second.ok()) << "a second server listens on port " << first->port();
  EXPECT_EQ(second.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_EQ(second.status().message(),
            absl::StrCat("cannot listen on ", o.listen, ": ", std::strerror(EADDRINUSE)));
  EXPECT_TRUE(Info(Channel(first->port())).ok());
}

// gRPC unlinks a unix socket's path before it binds: a second server on the path took it over,
// and the first served on, unreachable. Refused now, as a port in use is; a stale socket that
// nobody accepts on is replaced; a directory that does not exist is named (it said "a TCP
// address is needed").
TEST(Listen, AUnixSocketInUseIsRefusedAndAStaleOneReplaced) {
  const std::string dir = MakeTempDir("listen-unix");
  server::ServerOptions o = TestServerOptions();
  o.listen = "unix:" + dir + "/s.sock";
  o.metrics_listen = "";
  auto first = StartTestServer(o);
  ASSERT_NE(first, nullptr);
  auto second = server::DepthServer::Start(o);
  ASSERT_FALSE(second.ok()) << "a second server took over " << o.listen;
  EXPECT_EQ(second.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_EQ(second.status().message(),
            absl::StrCat("cannot listen on ", o.listen, ": ", std::strerror(EADDRINUSE),
                         " (another server accepts connections there)"));
  first.reset();
  // A socket left behind by a process that is gone.
  {
    const int fd = ::socket(AF_UNIX, SOCK_STREAM, 0);
    sockaddr_un addr{};
    addr.sun_family = AF_UNIX;
    const std::string path = dir + "/stale.sock";
    std::memcpy(addr.sun_path, path.c_str(), path.size());
    ASSERT_EQ(::bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)), 0);
    ::close(fd);
  }
  o.listen = "unix:" + dir + "/stale.sock";
  EXPECT_NE(StartTestServer(o), nullptr);
  o.listen = "unix:" + dir + "/missing/s.sock";
  auto missing = server::DepthServer::Start(o);
  ASSERT_FALSE(missing.ok());
  EXPECT_EQ(missing.status().message(),
            absl::StrCat("cannot listen on ", o.listen, ": cannot make a socket in ", dir,
                         "/missing: No such file or directory"));
}

TEST(Limits, InconsistentOrNonPositiveLimitsAreRefusedAtStartUp) {
  auto refused = [](void (*set)(server::ServerOptions&)) {
    server::ServerOptions o = TestServerOptions();
    set(o);
    return !server::DepthServer::Start(o).ok();
  };
  // Each refusal names its one flag, what it takes and what it got.
  auto message = [](void (*set)(server::ServerOptions&)) {
    server::ServerOptions o = TestServerOptions();
    set(o);
    auto started = server::DepthServer::Start(o);
    return started.ok() ? std::string("started") : std::string(started.status().message());
  };
  EXPECT_EQ(message([](server::ServerOptions& o) { o.max_streams = 0; }),
            "--max-streams must be at least 1, got 0");
  EXPECT_EQ(message([](server::ServerOptions& o) { o.max_streams_per_connection = -3; }),
            "--max-streams-per-connection must be at least 1, got -3");
  EXPECT_EQ(message([](server::ServerOptions& o) { o.handshake_timeout_ms = 0; }),
            "--handshake-timeout-ms must be at least 1, got 0");
  EXPECT_EQ(message([](server::ServerOptions& o) { o.max_connection_age_ms = 0; }),
            "--max-connection-age-ms must be at least 1, got 0");
  EXPECT_EQ(message([](server::ServerOptions& o) { o.grpc_max_threads = 1; }),
            "--grpc-max-threads must be at least 2, got 1");
  EXPECT_EQ(message([](server::ServerOptions& o) { o.max_batch_size = 65; }),
            "--max-batch-size must be in 1..64, got 65");
  EXPECT_EQ(message([](server::ServerOptions& o) { o.max_queue_delay_us = -5; }),
            "--max-queue-delay-us must be at least 0, got -5");
  EXPECT_EQ(message([](server::ServerOptions& o) { o.threads = -2; }),
            "--threads must be in 0..1024 (0: one per core), got -2");
  // 100000 threads ran for 14 minutes without serving and ignored SIGTERM; 100000
  // preprocessing threads aborted the server (an uncaught std::system_error).
  EXPECT_EQ(message([](server::ServerOptions& o) { o.threads = 100000; }),
            "--threads must be in 0..1024 (0: one per core), got 100000");
  EXPECT_EQ(message([](server::ServerOptions& o) { o.preprocess_threads = 100000; }),
            "--preprocess-threads must be in 1..1024, got 100000");
  // A negative drain grace was taken before and drained nothing.
  EXPECT_EQ(message([](server::ServerOptions& o) { o.shutdown_grace_ms = -1; }),
            "--shutdown-grace-ms must be at least 0, got -1");
  EXPECT_EQ(message([](server::ServerOptions& o) { o.max_message_bytes = 10; }),
            "--max-message-bytes must be in 1048576..2147483647 (1 MiB to 2 GiB), got 10");
  // gRPC takes 0 strikes for "no limit": a ping flood went unanswered by GOAWAY.
  EXPECT_EQ(message([](server::ServerOptions& o) { o.keepalive_max_ping_strikes = 0; }),
            "--keepalive-max-ping-strikes must be at least 1 (gRPC takes 0 for no limit), got 0");
  // Pings the client library sends every 20 s would all be strikes.
  EXPECT_TRUE(refused([](server::ServerOptions& o) { o.keepalive_min_ping_interval_ms = 30000; }));
  // gRPC's memory quota must hold a message each way.
  EXPECT_TRUE(refused([](server::ServerOptions& o) {
    o.max_message_bytes = 512 << 20;
    o.grpc_memory_bytes = 512 << 20;
  }));
}

}  // namespace
}  // namespace sm4depth::testing
