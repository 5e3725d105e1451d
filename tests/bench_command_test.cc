// `sm4depth bench` end to end: in process and through a server, open and closed loop, the
// stability rule (and its failure), the JSON, and bad arguments. Uses the tiny variant's seeded
// random weights and opencv-doc's vtest.avi, the command's default frames.
#include <gtest/gtest.h>

#include <algorithm>
#include <fstream>
#include <string>
#include <thread>

#include <nlohmann/json.hpp>

#include "fake_depth_server.h"
#include "server_process.h"
#include "test_support.h"

namespace sm4depth {
namespace {

const std::string kVideo = "/usr/share/doc/opencv-doc/examples/data/vtest.avi";

#define REQUIRE_VTEST()                                                               \
  if (!std::ifstream(kVideo).good()) {                                                \
    GTEST_SKIP() << kVideo << " not found (Debian's opencv-doc): bench tests skipped"; \
  }

struct BenchRun {
  int code = 0;
  std::string output;
  nlohmann::json json;  // null when the command wrote none
};

BenchRun Bench(const std::string& args, const std::string& name) {
  BenchRun r;
  const std::string json = testing::MakeTempDir("bench") + "/" + name + ".json";
  r.code = testing::RunCommand("env -u SM4DEPTH_CHECKPOINT " + testing::BinaryDir() +
                                   "/sm4depth bench " + args + " --json " + json,
                               &r.output);
  if (std::ifstream(json).good()) {
    auto parsed = nlohmann::json::parse(testing::ReadFileBytes(json), nullptr, false);
    EXPECT_FALSE(parsed.is_discarded()) << json << " is not JSON";
    if (!parsed.is_discarded()) r.json = std::move(parsed);
  }
  return r;
}

double Num(const nlohmann::json& j, const char* a, const char* b = nullptr) {
  const nlohmann::json* v = j.contains(a) ? &j.at(a) : nullptr;
  if (v && b) v = v->contains(b) ? &v->at(b) : nullptr;
  EXPECT_TRUE(v != nullptr && v->is_number()) << a << (b ? std::string(".") + b : "");
  return v && v->is_number() ? v->get<double>() : -1;
}

void ExpectSaneResult(const nlohmann::json& result, int streams) {
  EXPECT_GT(Num(result, "frames"), 0);
  EXPECT_EQ(Num(result, "errors"), 0);
  EXPECT_EQ(result.at("per_stream_fps").size(), static_cast<size_t>(streams));
  const double p50 = Num(result, "latency_ms", "p50"), p90 = Num(result, "latency_ms", "p90"),
               p99 = Num(result, "latency_ms", "p99");
  EXPECT_GT(p50, 0);
  EXPECT_LE(p50, p90);
  EXPECT_LE(p90, p99);
  // The round trip holds the server's own time, which holds the network's.
  EXPECT_GE(Num(result, "latency_ms", "mean"), Num(result, "server_ms", "total"));
  EXPECT_GE(Num(result, "server_ms", "total"), Num(result, "server_ms", "inference"));
  EXPECT_GT(Num(result, "server_ms", "preprocess"), 0);
  EXPECT_GT(Num(result, "server_ms", "postprocess"), 0);
  EXPECT_GE(Num(result, "mean_batch_size"), 1.0);
}

TEST(BenchCommand, InProcessClosedLoopIsStableAndKeepsTheNetworkBusy) {
  REQUIRE_VTEST();
  BenchRun r = Bench("--random-weights tiny:5 --streams 2 --seconds 1.5", "in_process");
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find("stable after"), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("throughput"), std::string::npos) << r.output;
  EXPECT_TRUE(r.json.at("stable").get<bool>());
  EXPECT_EQ(r.json.at("backend").get<std::string>(), "in process");
  EXPECT_EQ(r.json.at("mode").get<std::string>(), "max");
  EXPECT_EQ(r.json.at("max_batch_size"), 1);  // the in-process default
  EXPECT_GE(r.json.at("windows").size(), 3u);
  const nlohmann::json& result = r.json.at("result");
  ExpectSaneResult(result, 2);
  // Two streams with a window of 4 each: the network never waits for a frame.
  EXPECT_GE(Num(result, "network_busy"), 0.95);
  EXPECT_NEAR(Num(result, "throughput_fps"), Num(result, "network_fps"),
              0.05 * Num(result, "network_fps"));
}

TEST(BenchCommand, FourStreamsThroughAServerShareItFairly) {
  REQUIRE_VTEST();
  testing::ServerProcess server({"--random-weights", "tiny:5", "--max-batch-size", "4"}, "bench");
  ASSERT_TRUE(server.ok()) << server.log();
  // Windows of 8 s: per-stream throughput is a count of answers, and a closed loop of 4
  // streams x window 4 serves every stream 4 times per 16 frames, so a measurement that starts
  // or ends inside such a cycle is off by up to 4 frames per stream. In 3 windows of 3 s
  // (about 22 frames per stream with the tiny network) that alone gave 20 against 23, a
  // ratio of 0.87, on a fair scheduler (CI, 2026-12-17). Over 3 x 8 s, about 60 frames per
  // stream, it stays under 7 %.
  BenchRun r = Bench("--server " + server.address() + " --streams 4 --seconds 8", "server");
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.json.at("backend").get<std::string>(), "in process");
  // The server's batch size (ModelInfo's limits), not this command's in-process default of 1.
  EXPECT_EQ(r.json.at("max_batch_size"), 4);
  const nlohmann::json& result = r.json.at("result");
  ExpectSaneResult(result, 4);
  EXPECT_GE(Num(result, "network_busy"), 0.95);
  // No stream starved: per-stream throughput within 10 % of each other.
  EXPECT_GE(Num(result, "slowest_over_fastest"), 0.9) << r.output;
}

// `--json -`: standard output is the JSON alone (for jq), the report goes to standard error.
// It came first on standard output, so the JSON could not be parsed.
TEST(BenchCommand, JsonOnStandardOutputIsItsOnlyContent) {
  REQUIRE_VTEST();
  const std::string bench = "env -u SM4DEPTH_CHECKPOINT " + testing::BinaryDir() +
                            "/sm4depth bench --random-weights tiny:5 --seconds 0.5 "
                            "--max-windows 3 --json -";
  std::string out, err;
  testing::RunCommand("(" + bench + " 2>/dev/null)", &out);  // (RunCommand adds 2>&1)
  const auto parsed = nlohmann::json::parse(out, nullptr, false);
  ASSERT_FALSE(parsed.is_discarded()) << "standard output is not JSON:\n" << out;
  EXPECT_EQ(parsed.at("backend"), "in process");
  testing::RunCommand("(" + bench + " 2>&1 >/dev/null)", &err);
  EXPECT_NE(err.find("sm4depth bench: in process"), std::string::npos) << err;
  EXPECT_NE(err.find("throughput"), std::string::npos) << err;
}

TEST(BenchCommand, FixedRateIsHeld) {
  REQUIRE_VTEST();
  // 4 frames/s is well under what the tiny network does here (about 12). Open loop, a window
  // holds 20 +- 1-2 completions, and under CI's load (another test on the other core) the
  // latency wanders: windows of 5 s and a 25 % band, or the rule never settles (seen on a
  // fresh machine: 2.5 s windows, 10 % band, 10 windows without three agreeing).
  BenchRun r = Bench("--random-weights tiny:5 --fps 4 --seconds 5 --stability 25", "rate");
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(r.json.at("mode").get<std::string>(), "fps");
  const nlohmann::json& result = r.json.at("result");
  ExpectSaneResult(result, 1);
  EXPECT_NEAR(Num(result, "throughput_fps"), 4.0, 0.4);
  EXPECT_LT(Num(result, "network_busy"), 0.9);
}

TEST(BenchCommand, NoStableMeasurementIsAFailureWithTheWindowsReported) {
  REQUIRE_VTEST();
  BenchRun r = Bench("--random-weights tiny:5 --seconds 1 --max-windows 3 --stability 0.0001",
                "unstable");
  EXPECT_EQ(r.code, 1) << r.output;
  EXPECT_NE(r.output.find("no stable measurement in 3 windows"), std::string::npos) << r.output;
  EXPECT_FALSE(r.json.at("stable").get<bool>());
  EXPECT_EQ(r.json.at("windows").size(), 3u);
}

// One window without an answer (a machine busy for a moment, a slow first batch) is no failure:
// it stopped the run with "no frame answered", and the summary right after showed the frames
// later windows had. Three in a row are (a server that answers nothing).
TEST(BenchCommand, AnEmptyWindowIsNoFailureButThreeInARowAre) {
  REQUIRE_VTEST();
  testing::FakeBehaviour hold;
  hold.hold = true;
  {
    testing::FakeDepthServer server(hold);
    // Held from the first frame received (the run's start) for 2.3 s: its warm-up window and
    // window 1 see no answer; a third empty one would end at 4 s.
    std::thread release([&] {
      testing::WaitForCondition([&] { return !server.received().empty(); },
                                std::chrono::seconds(60));
      std::this_thread::sleep_for(std::chrono::milliseconds(2300));
      server.Release(1 << 30);
    });
    BenchRun r = Bench("--server " + server.address() + " --seconds 1 --max-windows 8 "
                       "--stability 100",
                       "empty-window");
    release.join();
    EXPECT_NE(r.output.find("sm4depth: window 1: 0.000 frames/s"), std::string::npos)
        << r.output;
    EXPECT_NE(r.output.find("sm4depth: window 3: "), std::string::npos) << r.output;
    EXPECT_EQ(r.output.find("no frame answered"), std::string::npos) << r.output;
  }
  testing::FakeDepthServer silent(hold);
  BenchRun r = Bench("--server " + silent.address() + " --seconds 0.3 --max-windows 8",
                     "silent");
  silent.Release(1 << 30);
  EXPECT_EQ(r.code, 1) << r.output;
  EXPECT_NE(r.output.find("no frame answered in 3 windows of 0.3 s in a row"), std::string::npos)
      << r.output;
}

// The network's busy share is the part of each window in which it ran: never over 100 %, and
// near it when it never waits. It was the sum of the runs of the frames answered in the window,
// so a window of 0.5 s with frames of 200 ms read 120 % when it held three answers (the first
// of which ran mostly before it) and 80 % when it held two.
TEST(BenchCommand, TheNetworksBusyShareIsThePartOfEachWindowItRan) {
  REQUIRE_VTEST();
  testing::FakeBehaviour slow;
  slow.network_ms = 200;
  testing::FakeDepthServer server(slow);
  BenchRun r = Bench("--server " + server.address() + " --streams 1 --seconds 0.5 "
                     "--max-windows 6 --stability 100",
                     "busy");
  ASSERT_EQ(r.code, 0) << r.output;
  ASSERT_GE(r.json.at("windows").size(), 3u);
  for (const nlohmann::json& w : r.json.at("windows")) {
    EXPECT_LE(Num(w, "network_busy"), 1.0 + 1e-9) << w.dump();
    EXPECT_GE(Num(w, "network_busy"), 0.85) << w.dump();
  }
  EXPECT_LE(Num(r.json.at("result"), "network_busy"), 1.0 + 1e-9);
  EXPECT_GE(Num(r.json.at("result"), "network_busy"), 0.9);
}

TEST(BenchCommand, BadArgumentsGiveOneLineAndExitCode2) {
  for (const char* args : {"--fps 2 --max", "--streams 0", "--seconds 0", "--video /no/such.avi",
                           "--fx -1", "--max-windows 2"}) {
    std::string output;
    const int code = testing::RunCommand(
        testing::BinaryDir() + "/sm4depth bench --random-weights tiny " + std::string(args), &output);
    EXPECT_EQ(code, 2) << args << "\n" << output;
    EXPECT_EQ(std::count(output.begin(), output.end(), '\n'), 1) << args << "\n" << output;
  }
  // Rates and windows at the ends of a double: --fps 1e-300 overflowed each frame's send time
  // and measured the closed loop; --seconds 1e300 overflowed each window's end, which came at
  // once ("no frame answered").
  const std::pair<const char*, const char*> refused[] = {
      {"--fps 1e-300", "--fps 1e-300 with --seconds 10 sends less than one frame per stream in a "
                       "window: raise --fps or --seconds"},
      {"--fps 0.5 --seconds 1", "--fps 0.5 with --seconds 1 sends less than one frame"},
      {"--seconds 1e300", "--seconds: must be a number in [0.001, 86400], got '1e300'"},
  };
  for (const auto& [args, message] : refused) {
    std::string output;
    const int code = testing::RunCommand(
        testing::BinaryDir() + "/sm4depth bench --random-weights tiny " + std::string(args), &output);
    EXPECT_EQ(code, 2) << args << "\n" << output;
    EXPECT_NE(output.find("sm4depth: " + std::string(message)), std::string::npos)
        << args << "\n" << output;
    EXPECT_EQ(std::count(output.begin(), output.end(), '\n'), 1) << args << "\n" << output;
  }
}

}  // namespace
}  // namespace sm4depth
