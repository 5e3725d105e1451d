// sm4depth-server: the streaming depth service. SIGTERM, SIGINT or SIGHUP stop it gracefully
// (exit 0); a second one during the drain stops it at once (exit 1).
#include <CLI/CLI.hpp>

#include <grpc/support/log.h>
#include <pthread.h>
#include <sys/resource.h>
#include <unistd.h>

#include <algorithm>
#include <csignal>
#include <cstdlib>
#include <cstring>
#include <iostream>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "depth_server.h"
#include "flag_checks.h"
#include "spdlog/pattern_formatter.h"
#include "spdlog/sinks/stdout_sinks.h"
#include "spdlog/spdlog.h"
#include "sm4depth/depth_model.h"
#include "sm4depth/process_allocator.h"
#include "sm4depth/readable_file.h"

namespace {

// %j: the message as a JSON string body (quotes, backslashes and control characters escaped).
class JsonMessageFlag : public spdlog::custom_flag_formatter {
 public:
  void format(const spdlog::details::log_msg& msg, const std::tm&,
              spdlog::memory_buf_t& dest) override {
    for (char c : msg.payload) {
      switch (c) {
        case '"': dest.append(std::string_view("\\\"")); break;
        case '\\': dest.append(std::string_view("\\\\")); break;
        case '\n': dest.append(std::string_view("\\n")); break;
        default:
          if (static_cast<unsigned char>(c) < 0x20) {
            char buf[8];
            std::snprintf(buf, sizeof(buf), "\\u%04x", c);
            dest.append(std::string_view(buf));
          } else {
            dest.push_back(c);
          }
      }
    }
  }
  std::unique_ptr<custom_flag_formatter> clone() const override {
    return std::make_unique<JsonMessageFlag>();
  }
};

// gRPC's own log lines ("E1217 13:11:42.070797765 21542 chttp2_server.cc:1045] ...") went to
// stderr beside ours in their own format: with --log-format json, a log collector got lines
// that are not JSON. They go through spdlog instead, at their own level (gRPC writes errors
// unless GRPC_VERBOSITY asks for more).
void LogFromGrpc(gpr_log_func_args* args) {
  const char* slash = std::strrchr(args->file, '/');
  const char* file = slash != nullptr ? slash + 1 : args->file;
  switch (args->severity) {
    case GPR_LOG_SEVERITY_ERROR:
      spdlog::error("grpc: {} ({}:{})", args->message, file, args->line);
      break;
    case GPR_LOG_SEVERITY_INFO:
      spdlog::info("grpc: {} ({}:{})", args->message, file, args->line);
      break;
    default:
      spdlog::debug("grpc: {} ({}:{})", args->message, file, args->line);
  }
}

void ConfigureLogging(const std::string& format) {
  auto logger = spdlog::stderr_logger_mt("sm4depth-server");
  if (format == "json") {
    auto formatter = std::make_unique<spdlog::pattern_formatter>();
    formatter->add_flag<JsonMessageFlag>('j').set_pattern(
        R"({"time":"%Y-%m-%dT%H:%M:%S.%e%z","level":"%l","logger":"%n","msg":"%j"})");
    logger->set_formatter(std::move(formatter));
  } else {
    logger->set_pattern("%Y-%m-%d %H:%M:%S.%e %^%l%$ %v");
  }
  spdlog::set_default_logger(logger);
  gpr_set_log_function(LogFromGrpc);
}

}  // namespace

int main(int argc, char** argv) {
  // Before any thread starts: the network's heap settings (one arena; see depth_model.h) for
  // glibc's malloc. With jemalloc (process_allocator.h) its malloc_conf does the same.
  sm4depth::RetainFreedMemory();
  // Open files up to the hard limit (a container's soft limit is often 1024): held
  // connections to the metrics endpoint and gRPC's share it (metrics.cc's ConnectionLimit).
  if (rlimit r{}; ::getrlimit(RLIMIT_NOFILE, &r) == 0 && r.rlim_cur < r.rlim_max) {
    r.rlim_cur = r.rlim_max;
    ::setrlimit(RLIMIT_NOFILE, &r);
  }
  sm4depth::server::ServerOptions o;
  std::string log_format = "text";
  CLI::App app{"sm4depth-server: streaming monocular metric depth (SM4Depth) over gRPC"};
  app.set_version_flag("--version", sm4depth::server::kServerVersion);
  CLI::Option* config =
      app.set_config("--config", "", "read these flags from a TOML/INI file (same keys)");
  // A key that is no flag (max_batch_size, a [section]) is an error, not silently ignored.
  app.allow_config_extras(CLI::config_extras_mode::error);
  auto* ckpt = app.add_option("--checkpoint", o.checkpoint,
                              "checkpoint: the authors' best_ckpt (torch.save zip) or safetensors");
  app.add_option("--random-weights", o.random_weights,
                 "VARIANT[:SEED]: a labelled, randomly initialised network instead (tests)")
      ->excludes(ckpt);
  // The two addresses also come from the environment (the container image sets both, and its
  // HEALTHCHECK's `sm4depth health` reads SM4DEPTH_LISTEN); a flag wins over the variable.
  app.add_option("--listen", o.listen, "gRPC address")
      ->envname("SM4DEPTH_LISTEN")
      ->capture_default_str();
  app.add_option("--device", o.device, "cpu, cuda or cuda:N")->capture_default_str();
  app.add_option("--precision", o.precision, "fp32; bf16 (CPUs with AVX512-BF16 or AMX, and CUDA); fp16 (CUDA)")->capture_default_str();
  app.add_flag("--cuda-graphs", o.cuda_graphs,
               "CUDA: capture each batch size's forward as a CUDA graph at warm-up and replay it");
  app.add_option("--threads", o.threads, "the network's intra-op threads (0: one per core)")
      ->capture_default_str();
  app.add_option("--preprocess-threads", o.preprocess_threads,
                 "workers for decoding, FOV alignment and postprocessing")
      ->capture_default_str();
  app.add_option("--max-batch-size", o.max_batch_size, "frames per batch, across streams")
      ->capture_default_str();
  app.add_option("--max-queue-delay-us", o.max_queue_delay_us,
                 "longest a ready frame waits for a fuller batch")
      ->capture_default_str();
  app.add_option("--max-queue-frames", o.max_queue_frames,
                 "frames admitted and not yet running, over all streams")
      ->capture_default_str();
  app.add_option("--max-inflight-per-stream", o.max_inflight_per_stream,
                 "frames of one stream received and not yet answered")
      ->capture_default_str();
  app.add_option("--drop-policy", o.drop_policy,
                 "at a limit: block (stop reading: backpressure), drop-oldest (answer the oldest "
                 "queued frame RESOURCE_EXHAUSTED), latest-only (a new frame supersedes the "
                 "stream's queued one; for live cameras)")
      ->check(CLI::IsMember({"block", "drop-oldest", "latest-only"}))
      ->capture_default_str();
  app.add_option("--metrics-listen", o.metrics_listen,
                 "HOST:PORT for HTTP /metrics (Prometheus) and /healthz; empty: off")
      ->envname("SM4DEPTH_METRICS_LISTEN")
      ->capture_default_str();
  app.add_option("--max-frame-pixels", o.max_frame_pixels,
                 "larger images (by their header) are answered RESOURCE_EXHAUSTED")
      ->capture_default_str();
  app.add_option("--max-message-bytes", o.max_message_bytes,
                 "largest gRPC message either way (the client library uses the same default)")
      ->capture_default_str();
  app.add_flag("--reflection", o.reflection, "serve gRPC reflection (for grpcurl)");
  // Security (docs/SECURITY.md).
  sm4depth::server::SecurityOptions& sec = o.security;
  app.add_option("--tls-cert", sec.tls_cert, "PEM certificate chain: serve TLS (with --tls-key)");
  app.add_option("--tls-key", sec.tls_key, "PEM private key of --tls-cert");
  app.add_option("--tls-client-ca", sec.tls_client_ca,
                 "PEM roots: require client certificates signed by them (mTLS)");
  app.add_option("--tls-reload-interval-s", sec.tls_reload_interval_s,
                 "how often the TLS files are re-read (renewed certificates, no restart)")
      ->capture_default_str();
  app.add_option("--auth-token-file", sec.auth_token_file,
                 "bearer tokens, one per line: every call but health needs one (TLS only); "
                 "re-read when the file changes");
  app.add_flag("--insecure", sec.insecure,
               "serve plain text on an address that is not loopback (unencrypted, "
               "unauthenticated: behind a trusted network boundary only)")
      ->envname("SM4DEPTH_INSECURE");
  // Abuse limits (docs/SECURITY.md says what each protects).
  app.add_option("--max-streams", o.max_streams,
                 "open streams over all connections; more are refused RESOURCE_EXHAUSTED")
      ->capture_default_str();
  app.add_option("--max-streams-per-connection", o.max_streams_per_connection,
                 "concurrent streams on one connection (HTTP/2); more wait")
      ->capture_default_str();
  app.add_option("--keepalive-min-ping-interval-ms", o.keepalive_min_ping_interval_ms,
                 "pings closer than this are strikes")
      ->capture_default_str();
  app.add_option("--keepalive-max-ping-strikes", o.keepalive_max_ping_strikes,
                 "strikes before GOAWAY too_many_pings")
      ->capture_default_str();
  app.add_option("--max-connection-idle-ms", o.max_connection_idle_ms,
                 "a connection without streams this long is closed")
      ->capture_default_str();
  app.add_option("--max-connection-age-ms", o.max_connection_age_ms,
                 "GOAWAY after this (clients reconnect and re-resolve)")
      ->capture_default_str();
  app.add_option("--max-connection-age-grace-ms", o.max_connection_age_grace_ms,
                 "streams open at GOAWAY may run this long (longer than a stream)")
      ->capture_default_str();
  app.add_option("--handshake-timeout-ms", o.handshake_timeout_ms,
                 "a connection's TLS/HTTP2 handshake must finish within this")
      ->capture_default_str();
  app.add_option("--grpc-memory-bytes", o.grpc_memory_bytes,
                 "gRPC's resource quota: memory for transport buffers")
      ->capture_default_str();
  app.add_option("--grpc-max-threads", o.grpc_max_threads,
                 "gRPC's resource quota: threads")
      ->capture_default_str();
  app.add_option("--log-format", log_format, "text or json")
      ->check(CLI::IsMember({"text", "json"}))
      ->capture_default_str();
  app.add_option("--shutdown-grace-ms", o.shutdown_grace_ms,
                 "how long SIGTERM waits for frames in flight")
      ->capture_default_str();
  auto config_file = [config] {
    return config->results().empty() ? std::string() : config->results().front();
  };
  sm4depth::cli::DecimalIntegers(app);
  try {
    app.parse(argc, argv);
  } catch (const CLI::CallForHelp&) {
    std::cout << app.help();
    return 0;
  } catch (const CLI::CallForVersion&) {
    std::cout << app.version() << "\n";
    return 0;
  } catch (const CLI::FileError&) {
    // CLI11 says "X was not readable (missing?)" for --config X (also for a directory).
    const std::string file = config_file();
    const absl::Status readable = sm4depth::CheckReadableFile(file, "--config");
    std::cerr << "sm4depth-server: "
              << (readable.ok() ? absl::StrCat("cannot read --config ", file) : readable.message())
              << "\n";
    return 2;
  } catch (const CLI::ConfigError& e) {
    // CLI11 says "INI was not able to parse max_batch_size" for a key that is no flag, and
    // "... server.++" for a [server] section: say which key, and what the keys are.
    const std::string what = e.what();
    const std::string prefix = "INI was not able to parse ";
    const std::string file = config_file();
    if (!absl::StartsWith(what, prefix)) {
      std::cerr << "sm4depth-server: --config " << file << ": " << what << "\n";
      return 2;
    }
    std::string key = what.substr(prefix.size());
    if (absl::EndsWith(key, ".++")) key = "[" + key.substr(0, key.size() - 3) + "]";
    std::string dashed = key;
    std::replace(dashed.begin(), dashed.end(), '_', '-');
    const bool near = dashed != key && app.get_option_no_throw("--" + dashed) != nullptr;
    std::cerr << "sm4depth-server: --config " << file << ": '" << key << "' is not a flag"
              << (near ? absl::StrCat(" (did you mean ", dashed, "?)") : std::string())
              << "; the keys are the flags without '--' (max-batch-size = 4), no [sections]\n";
    return 2;
  } catch (const CLI::ParseError& e) {
    std::cerr << "sm4depth-server: " << sm4depth::cli::FlagErrorMessage(app, e)
              << " (see --help)\n";
    return 2;
  }
  ConfigureLogging(log_format);

  // The line a failure after the flags ends with: JSON too with --log-format json (it was the
  // one plain line in a JSON log).
  auto fatal = [&](absl::string_view message) {
    if (log_format == "json") {
      spdlog::critical("{}", std::string(message));
    } else {
      std::cerr << "sm4depth-server: " << message << "\n";
    }
  };

  // Signals go to a waiting thread only: block them before any thread starts. SIGHUP (the
  // terminal closed, a supervisor's stop) drains as SIGTERM does: it killed the server at
  // once, and the frames in flight were lost.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGTERM);
  sigaddset(&signals, SIGINT);
  sigaddset(&signals, SIGHUP);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);

  auto server = sm4depth::server::DepthServer::Start(o);
  if (!server.ok()) {
    fatal(server.status().message());
    return server.status().code() == absl::StatusCode::kUnavailable ? 1 : 2;
  }
  // After Start: a refused flag or checkpoint is one line on stderr and nothing else.
  spdlog::info("heap: {}", sm4depth::ProcessHeapState().description);
  // Wait for a signal, or for model loading to fail.
  std::atomic<bool> load_failed{false};
  std::thread watcher([&] {
    absl::Status st = (*server)->WaitUntilServing(std::chrono::hours(24 * 365));
    // CANCELLED: the warm-up was stopped by the signal being handled, not a failure.
    if (!st.ok() && !absl::IsDeadlineExceeded(st) && !absl::IsCancelled(st)) {
      load_failed.store(true);
      kill(getpid(), SIGTERM);
    }
  });
  auto name = [](int sig) {
    return sig == SIGTERM ? "SIGTERM" : sig == SIGINT ? "SIGINT" : "SIGHUP";
  };
  int sig = 0;
  sigwait(&signals, &sig);
  if (!load_failed.load()) spdlog::info("received {}", name(sig));
  // A second signal during the drain (up to --shutdown-grace-ms, 30 s) stops at once, as a
  // second Ctrl-C does: it was ignored, and only SIGKILL ended a long drain. Exit 1: the frames
  // still in flight are not answered.
  // By value: the thread is detached, and main's locals are gone once it returns.
  std::thread second([signals, name] {
    int again = 0;
    sigwait(&signals, &again);
    spdlog::warn("received {} during the drain: exiting without answering the frames in flight",
                 name(again));
    spdlog::default_logger()->flush();
    std::_Exit(1);
  });
  second.detach();
  (*server)->Shutdown();
  if (watcher.joinable()) watcher.join();
  if (load_failed.load()) {
    fatal((*server)->load_status().message());
    return 2;
  }
  return 0;
}
