// Scale-out, proved on one machine: three sm4depth-server processes, six streams through the
// client library with all three as targets. Streams land on every replica; one replica gets
// SIGTERM mid-run and drains (exit 0, nothing cancelled), its streams go on on the others, and
// every frame of every stream is answered exactly once, in order. Also `sm4depth health` (the
// container image's HEALTHCHECK) and the servers' address variables.
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/socket.h>
#include <unistd.h>

#include <atomic>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include "server_process.h"
#include "service_test_support.h"
#include "sm4depth/client.h"
#include "test_support.h"

namespace sm4depth {
namespace {

using testing::RunCommand;
using testing::ServerProcess;

constexpr char kWeights[] = "tiny:11";
constexpr int kStreams = 6;
constexpr int kFrames = 60;

DepthFrame Frame(int stream, int64_t i) {
  DepthFrame f;
  f.image = testing::SyntheticImage(160, 120, static_cast<int>((i + stream) % 13));
  f.intrinsics = Intrinsics(150, 150);
  f.index = i;
  return f;
}

double Metric(int metrics_port, const std::string& name) {
  auto m = testing::ScrapeMetrics(metrics_port);
  return m.count(name) ? m[name] : 0;
}

const char kOkFrames[] = "sm4depth_frames_total{status=\"ok\"}";

struct Stream {
  std::mutex mu;
  std::vector<DepthResult> results;
  size_t size() {
    std::lock_guard<std::mutex> lock(mu);
    return results.size();
  }
};

TEST(ScaleOut, SixStreamsOverThreeServersOneDrainsMidRunEveryFrameOnceInOrder) {
  std::vector<std::unique_ptr<ServerProcess>> servers;
  std::string targets;
  for (const char* name : {"a", "b", "c"}) {
    servers.push_back(std::make_unique<ServerProcess>(
        std::vector<std::string>{"--random-weights", kWeights, "--threads", "1",
                                 "--preprocess-threads", "1"},
        name));
    ASSERT_TRUE(servers.back()->ok()) << servers.back()->log();
    targets += (targets.empty() ? "" : ",") + servers.back()->address();
  }
  ClientOptions co;
  co.targets = targets;
  co.connect_timeout = std::chrono::seconds(30);
  auto client = DepthClient::Create(co);
  ASSERT_TRUE(client.ok()) << client.status();

  std::vector<std::unique_ptr<Stream>> streams;
  std::vector<std::unique_ptr<DepthSession>> sessions;
  for (int s = 0; s < kStreams; ++s) {
    streams.push_back(std::make_unique<Stream>());
    SessionOptions so;
    so.window = 4;
    Stream* out = streams.back().get();
    so.on_result = [out](DepthResult r) {
      std::lock_guard<std::mutex> lock(out->mu);
      out->results.push_back(std::move(r));
    };
    auto session = (*client)->OpenSession(so);
    ASSERT_TRUE(session.ok()) << session.status();
    sessions.push_back(std::move(*session));
  }
  // Each stream sends its frames from its own thread; the first third go before the drain.
  std::atomic<bool> drain_started{false};
  std::vector<std::thread> senders;
  std::atomic<int> send_errors{0};
  for (int s = 0; s < kStreams; ++s) {
    senders.emplace_back([&, s] {
      for (int i = 0; i < kFrames; ++i) {
        if (i == kFrames / 3) {
          while (!drain_started.load()) std::this_thread::sleep_for(std::chrono::milliseconds(5));
        }
        if (!sessions[s]->Send(Frame(s, i)).ok()) ++send_errors;
      }
    });
  }
  // Every stream has answers, and every replica carries streams and has answered frames.
  ASSERT_TRUE(testing::WaitForCondition(
      [&] {
        for (auto& st : streams) {
          if (st->size() < 5) return false;
        }
        return true;
      },
      std::chrono::seconds(120)));
  std::vector<double> active(servers.size());
  for (size_t i = 0; i < servers.size(); ++i) {
    active[i] = Metric(servers[i]->metrics_port(), "sm4depth_streams_active");
    EXPECT_GE(active[i], 1) << "replica " << i << " carries no stream";
    EXPECT_GT(Metric(servers[i]->metrics_port(), kOkFrames), 0) << "replica " << i;
  }
  ServerProcess& drained = *servers[0];
  std::atomic<int> drained_exit{-1};
  std::thread stopper([&] { drained_exit = drained.Stop(SIGTERM); });
  drain_started = true;
  for (auto& t : senders) t.join();
  EXPECT_EQ(send_errors.load(), 0);
  for (int s = 0; s < kStreams; ++s) {
    absl::Status st = sessions[s]->Close();
    EXPECT_TRUE(st.ok()) << "stream " << s << ": " << st;
  }
  stopper.join();
  EXPECT_EQ(drained_exit.load(), 0) << "a drained server exits 0\n" << drained.log();
  EXPECT_NE(drained.log().find("received SIGTERM"), std::string::npos);
  EXPECT_EQ(drained.log().find("still in flight"), std::string::npos)
      << "the drain cancelled frames:\n" << drained.log();

  int64_t reconnects = 0;
  for (int s = 0; s < kStreams; ++s) {
    std::lock_guard<std::mutex> lock(streams[s]->mu);
    const auto& results = streams[s]->results;
    ASSERT_EQ(results.size(), static_cast<size_t>(kFrames)) << "stream " << s;
    for (int i = 0; i < kFrames; ++i) {
      EXPECT_EQ(results[i].sequence, static_cast<uint64_t>(i)) << "stream " << s << " order";
      EXPECT_EQ(results[i].index, i) << "stream " << s;
      EXPECT_TRUE(results[i].ok()) << "stream " << s << " frame " << i << ": "
                                   << results[i].status;
    }
    reconnects += sessions[s]->stats().reconnects;
  }
  EXPECT_GE(reconnects, static_cast<int64_t>(active[0])) << "the drained replica's streams moved";
  // The rest of the run was carried by the survivors.
  double survivors_ok = 0;
  for (size_t i = 1; i < servers.size(); ++i) {
    survivors_ok += Metric(servers[i]->metrics_port(), kOkFrames);
    // Close() returns once every answer is in; the server ends its side of the call after
    // that (TRAP: read at once, CI once saw 2 streams still active). Every stream must end.
    EXPECT_TRUE(testing::WaitForCondition(
        [&] { return Metric(servers[i]->metrics_port(), "sm4depth_streams_active") == 0; },
        std::chrono::seconds(10)))
        << "replica " << i << ": "
        << Metric(servers[i]->metrics_port(), "sm4depth_streams_active") << " streams still active";
  }
  EXPECT_GE(survivors_ok, kStreams * kFrames * 2 / 3);
}

int FreePort() {
  int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  socklen_t len = sizeof(addr);
  ::bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr));
  ::getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len);
  ::close(fd);
  return ntohs(addr.sin_port);
}

std::string Cli() { return testing::BinaryDir() + "/sm4depth"; }

// Tried as an operator would, in a container whose open-file limit is 1024: 1100 slow clients
// of the metrics endpoint took every file the process may open (it allowed 1024 connections);
// gRPC's accept failed with EMFILE and took no connection again, while /healthz said SERVING.
// The endpoint now takes at most a quarter of the limit, and health answers on new
// connections while more clients than that hold on.
TEST(Health, HeldMetricsConnectionsLeaveOpenFilesForGrpc) {
  ServerProcess server({"--random-weights", kWeights, "--threads", "1"}, "few-files",
                       {"prlimit", "--nofile=256:256"});
  ASSERT_TRUE(server.ok()) << server.log();
  std::vector<int> held;
  for (int i = 0; i < 300; ++i) {
    const int fd = testing::ConnectLoopback(server.metrics_port(), "GET /metrics HTTP/1.1\r\n");
    if (fd >= 0) held.push_back(fd);
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(500));  // accepted, or closed
  for (int i = 0; i < 3; ++i) {
    std::string out;
    EXPECT_EQ(RunCommand(Cli() + " health " + server.address() + " --timeout 5 2>&1", &out), 0)
        << out << "\n" << server.log();
  }
  for (int fd : held) ::close(fd);
  EXPECT_EQ(server.log().find("Too many open files"), std::string::npos) << server.log();
}

// Tried as an operator would: SIGHUP (a closed terminal, a supervisor's stop) killed the server
// at once (exit 129, no line), and the frames in flight were lost; it drains as SIGTERM does.
// A second signal during a drain was ignored, so only SIGKILL ended a long one; it now stops
// at once, exit 1.
TEST(Signals, SighupDrainsAsSigtermAndASecondSignalStopsAtOnce) {
  {
    ServerProcess server({"--random-weights", kWeights, "--threads", "1"}, "hup");
    ASSERT_TRUE(server.ok()) << server.log();
    EXPECT_EQ(server.Stop(SIGHUP), 0) << server.log();
    EXPECT_NE(server.log().find("received SIGHUP"), std::string::npos) << server.log();
    EXPECT_NE(server.log().find("stopped"), std::string::npos) << server.log();
  }
  // A drain of several base07 frames on one thread (seconds), cut short by the second signal.
  ServerProcess server({"--random-weights", "base07", "--threads", "1", "--max-batch-size", "1"},
                       "twice");
  ASSERT_TRUE(server.ok()) << server.log();
  const std::string dir = testing::MakeTempDir("signals-twice");
  std::thread client([&] {
    std::string out;
    RunCommand(Cli() + " video /usr/share/doc/opencv-doc/examples/data/vtest.avi --server " +
                   server.address() + " --fx 700 --fy 700 --max-frames 12 --window 8 "
                   "--connect-timeout 2 --out " + dir + " --depth-exr > /dev/null 2>&1",
               &out);
  });
  const auto start = std::chrono::steady_clock::now();
  while (Metric(server.metrics_port(), "sm4depth_frames_in_flight") < 4 &&
         std::chrono::steady_clock::now() - start < std::chrono::seconds(60)) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  ASSERT_GE(Metric(server.metrics_port(), "sm4depth_frames_in_flight"), 4) << server.log();
  ::kill(server.pid(), SIGTERM);
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  const auto second = std::chrono::steady_clock::now();
  EXPECT_EQ(server.Stop(SIGINT), 1) << server.log();
  EXPECT_LT(std::chrono::steady_clock::now() - second, std::chrono::seconds(3));
  EXPECT_NE(server.log().find("received SIGINT during the drain: exiting without answering the "
                              "frames in flight"),
            std::string::npos)
      << server.log();
  client.join();
}

TEST(Health, ServingIsExitZeroAndTheAddressComesFromSm4depthListen) {
  ServerProcess server({"--random-weights", kWeights, "--threads", "1"});
  ASSERT_TRUE(server.ok()) << server.log();
  std::string out;
  EXPECT_EQ(RunCommand(Cli() + " health " + server.address() + " 2>&1", &out), 0) << out;
  EXPECT_NE(out.find("SERVING"), std::string::npos) << out;
  // The image's HEALTHCHECK: no address, SM4DEPTH_LISTEN as the server got it (wildcard host).
  const std::string port = std::to_string(server.port());
  out.clear();
  EXPECT_EQ(RunCommand("SM4DEPTH_LISTEN=0.0.0.0:" + port + " " + Cli() + " health -q 2>&1", &out),
            0)
      << out;
  EXPECT_EQ(out, "");
}

TEST(Health, NoServerIsExitOneInTimeAndABadAddressExitTwo) {
  std::string out;
  const auto start = std::chrono::steady_clock::now();
  const std::string addr = "127.0.0.1:" + std::to_string(FreePort());
  EXPECT_EQ(RunCommand(Cli() + " health " + addr + " --timeout 1 2>&1", &out), 1) << out;
  EXPECT_LT(std::chrono::steady_clock::now() - start, std::chrono::seconds(5));
  EXPECT_NE(out.find("sm4depth: "), std::string::npos) << out;
  EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 1) << "one line: " << out;
  EXPECT_EQ(RunCommand(Cli() + " health 'not an address' 2>&1", &out), 2) << out;
  EXPECT_EQ(RunCommand(Cli() + " health ::1 --timeout 1 2>&1", &out), 2) << out;
  EXPECT_NE(out.find("an IPv6 address goes in brackets"), std::string::npos) << out;
  EXPECT_EQ(RunCommand(Cli() + " health " + addr + " --timeout 0 2>&1", &out), 2) << out;
}

// A list is checked server by server: "a,b: SERVING" was printed when only a was.
TEST(Health, EachServerOfAListIsCheckedAndAllMustServe) {
  ServerProcess server({"--random-weights", kWeights, "--threads", "1"});
  ASSERT_TRUE(server.ok()) << server.log();
  const std::string down = "127.0.0.1:" + std::to_string(FreePort());
  std::string out;
  EXPECT_EQ(RunCommand(Cli() + " health " + server.address() + "," + down +
                           " --timeout 1 2>&1",
                       &out),
            1)
      << out;
  EXPECT_NE(out.find(server.address() + ": SERVING\n"), std::string::npos) << out;
  EXPECT_NE(out.find("sm4depth: no sm4depth-server at " + down + " was reachable"),
            std::string::npos)
      << out;
  EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 2) << out;
  out.clear();
  EXPECT_EQ(RunCommand(Cli() + " health " + server.address() + "," + server.address() +
                           " 2>&1",
                       &out),
            0)
      << out;
  EXPECT_EQ(out, server.address() + ": SERVING\n" + server.address() + ": SERVING\n");
}

// The container image sets SM4DEPTH_LISTEN / SM4DEPTH_METRICS_LISTEN instead of flags.
TEST(Health, TheServerListensWhereItsEnvironmentSays) {
  const int port = FreePort();
  const int metrics_port = FreePort();
  const std::string server = testing::BinaryDir() + "/sm4depth-server";
  const std::string script =
      "SM4DEPTH_LISTEN=127.0.0.1:" + std::to_string(port) +
      " SM4DEPTH_METRICS_LISTEN=127.0.0.1:" + std::to_string(metrics_port) + " " + server +
      " --random-weights tiny:1 --threads 1 >/dev/null 2>&1 & p=$!; ok=1; "
      "for i in $(seq 60); do " + Cli() + " health -q --timeout 1 127.0.0.1:" +
      std::to_string(port) + " && ok=0 && break; sleep 0.5; done; "
      "if [ $ok = 0 ]; then exec 3<>/dev/tcp/127.0.0.1/" + std::to_string(metrics_port) +
      " && printf \"GET /healthz HTTP/1.0\\r\\n\\r\\n\" >&3 && grep -q SERVING <&3 || ok=3; fi; kill -TERM $p; wait $p; rc=$?; [ $ok = 0 ] && exit $rc; exit $ok";
  std::string out;
  EXPECT_EQ(RunCommand("bash -c '" + script + "' 2>&1", &out), 0) << out;
}

// The Kubernetes ConfigMap and compose pass flags as a TOML file (--config): a key that is no
// flag is refused at start-up, not ignored.
TEST(Health, AConfigFileKeyThatIsNoFlagIsRefused) {
  const std::string dir = testing::MakeTempDir("config");
  testing::WriteFileBytes(dir + "/server.toml", "max_batch_size = 4\n");
  std::string out;
  EXPECT_EQ(RunCommand(testing::BinaryDir() + "/sm4depth-server --random-weights tiny:1 --config " +
                           dir + "/server.toml",
                       &out),
            2)
      << out;
  EXPECT_NE(out.find("max_batch_size"), std::string::npos) << out;
  EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 1) << "one line: " << out;
}

}  // namespace
}  // namespace sm4depth
