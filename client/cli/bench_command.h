// `sm4depth bench`: a load generator on the client library. S streams of real frames (vtest.avi
// by default) at a fixed rate or as fast as their windows allow, in process or through servers;
// measured in fixed windows until the last three agree within 10 % (Triton perf_analyzer's
// rule), then throughput, per-stream throughput, round-trip latency percentiles and the
// server-side split from the answers' own timings, in text and JSON.
#ifndef SM4DEPTH_CLIENT_CLI_BENCH_COMMAND_H_
#define SM4DEPTH_CLIENT_CLI_BENCH_COMMAND_H_

#include <CLI/CLI.hpp>

#include <functional>

namespace sm4depth::cli {

std::function<int()> AddBenchCommand(CLI::App& app);

}  // namespace sm4depth::cli

#endif  // SM4DEPTH_CLIENT_CLI_BENCH_COMMAND_H_
