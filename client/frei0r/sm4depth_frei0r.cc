// sm4depth.so: a frei0r filter (FFmpeg's -vf frei0r, MLT's frei0r.sm4depth: Kdenlive, Shotcut)
// that turns each frame into a depth matte, through sm4depth-server or in process, with the
// client library. The C entry points are written against frei0r.h directly, with a constant
// parameter table: frei0r.hpp keeps its parameter list in a static vector that every
// constructed instance clears and refills, which races when a host constructs instances from
// several threads (frei0r allows that).
//
// frei0r's update is synchronous (the depth of this frame goes into this call's output), so a
// session keeps one frame in flight: more would return depth for an earlier frame.
#include <dlfcn.h>

extern "C" {
#include <frei0r.h>
}

#include <chrono>
#include <cmath>
#include <cstdlib>
#include <iostream>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>

#include <opencv2/imgproc.hpp>

#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_replace.h"
#include "absl/strings/str_format.h"
#include "depth_matte.h"
#include "sm4depth/client.h"
#include "sm4depth/embedded.h"

#define SM4DEPTH_EXPORT extern "C" __attribute__((visibility("default")))

namespace sm4depth::frei0r_plugin {
namespace {

constexpr double kPi = 3.14159265358979323846;

struct ParamSpec {
  const char* name;
  int type;
  const char* explanation;
};

// In this order; doubles are frei0r's [0, 1], mapped linearly as stated.
constexpr ParamSpec kParams[] = {
    {"server", F0R_PARAM_STRING,
     "sm4depth-server HOST:PORT[,HOST:PORT...]; empty: $SM4DEPTH_SERVER when set (and weights "
     "empty), else the network in this process"},
    {"weights", F0R_PARAM_STRING,
     "in process: a checkpoint path (default $SM4DEPTH_CHECKPOINT), or random:VARIANT[:SEED] "
     "for an untrained network"},
    {"hfov", F0R_PARAM_DOUBLE,
     "horizontal field of view: degrees = 20 + 140 x (default 60); fx = fy = W / 2 / "
     "tan(hfov / 2), principal point at the centre"},
    {"near", F0R_PARAM_DOUBLE, "nearest depth of the matte: metres = 10 x (default 0.5), white"},
    {"far", F0R_PARAM_DOUBLE, "farthest depth of the matte: metres = 200 x (default 80), black"},
    {"output", F0R_PARAM_STRING,
     "grey (inverse depth, near white), colour (the same through turbo), or side-by-side "
     "(input | colour depth, for previews); empty: grey"},
    {"stabilize", F0R_PARAM_BOOL,
     "stable video depth (default off, or $SM4DEPTH_FREI0R_STABILIZE): the scene scale and "
     "static pixels smoothed over the frames this instance renders, in order; reset at a cut "
     "or a jump of over 1 s (and 4x the usual step)"},
};
constexpr int kParamCount = sizeof(kParams) / sizeof(kParams[0]);

constexpr char kExplanation[] =
    "Metric depth (SM4Depth) of every frame as an 8-bit matte: grey = inverse depth between "
    "near (white) and far (black), pixels outside the network's field of view transparent. "
    "Through sm4depth-server (parameter server) or in this process (parameter weights). An "
    "unreachable server, a refused frame or a timeout gives a transparent black frame and one "
    "log line per failure burst; the next frame tries again. For metric work use "
    "`sm4depth video` (EXR, 16-bit PNG).";

// A deadline from the environment: FALLBACK when unset or empty; a value that is no whole
// number of milliseconds >= 1 is an error (a frame failure like any other), not the default.
absl::StatusOr<std::chrono::milliseconds> EnvMillis(const char* name, int64_t fallback) {
  const char* v = std::getenv(name);
  if (v == nullptr || *v == '\0') return std::chrono::milliseconds(fallback);
  int64_t ms = 0;
  if (!absl::SimpleAtoi(v, &ms) || ms < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat(name, " must be a whole number of milliseconds >= 1, got '", v, "'"));
  }
  return std::chrono::milliseconds(ms);
}

// A switch from the environment: FALLBACK when unset or empty; 1/0 (true/false, yes/no), or
// an error saying what 1 means.
absl::StatusOr<bool> EnvBool(const char* name, const char* one_means, bool fallback) {
  const char* v = std::getenv(name);
  if (v == nullptr || *v == '\0') return fallback;
  bool on = false;
  if (!absl::SimpleAtob(v, &on)) {
    return absl::InvalidArgumentError(
        absl::StrCat(name, " must be 1 (", one_means, ") or 0, got '", v, "'"));
  }
  return on;
}

// Back ends shared by every instance with the same configuration, for as long as the plugin is
// loaded: hosts create and destroy instances freely (MLT makes a new one when the frame size or
// thread changes), and the network should load once. Released by f0r_deinit.
class BackendCache {
 public:
  static absl::StatusOr<std::shared_ptr<DepthBackend>> Get(const std::string& server,
                                                           const std::string& weights) {
    std::lock_guard<std::mutex> lock(mu_);
    const std::string key = server.empty() ? "weights:" + weights : "server:" + server;
    auto it = Cache().find(key);
    if (it != Cache().end()) return it->second;
    absl::StatusOr<std::unique_ptr<DepthBackend>> made = Make(server, weights);
    if (!made.ok()) return made.status();
    std::shared_ptr<DepthBackend> backend(std::move(*made));
    Cache()[key] = backend;
    return backend;
  }
  static void Clear() {
    std::lock_guard<std::mutex> lock(mu_);
    Cache().clear();
  }

 private:
  // TRAP: never destroyed at exit. A host that exits without f0r_deinit would otherwise stop
  // the network's threads from a static destructor, after LibTorch's own statics are gone.
  static std::map<std::string, std::shared_ptr<DepthBackend>>& Cache() {
    static auto* cache = new std::map<std::string, std::shared_ptr<DepthBackend>>();
    return *cache;
  }
  static inline std::mutex mu_;

  static absl::StatusOr<std::unique_ptr<DepthBackend>> Make(const std::string& server,
                                                            const std::string& weights) {
    if (!server.empty()) {
      ClientOptions o;
      o.targets = server;
      // A host waits for each frame: fail over quickly, or give the frame up.
      auto connect_timeout = EnvMillis("SM4DEPTH_FREI0R_CONNECT_TIMEOUT_MS", 2000);
      if (!connect_timeout.ok()) return connect_timeout.status();
      o.connect_timeout = *connect_timeout;
      o.retry.max_attempts = 2;
      // Hosts pass no flags: TLS and the token come from the environment, named as the CLI's
      // flags (docs/EDITORS.md).
      auto env = [](const char* name) {
        const char* v = std::getenv(name);
        return std::string(v != nullptr ? v : "");
      };
      auto tls = EnvBool("SM4DEPTH_TLS", "TLS with the system's roots", false);
      if (!tls.ok()) return tls.status();
      o.tls.enabled = *tls;
      o.tls.ca_file = env("SM4DEPTH_TLS_CA");
      o.tls.cert_file = env("SM4DEPTH_TLS_CERT");
      o.tls.key_file = env("SM4DEPTH_TLS_KEY");
      o.tls.server_name = env("SM4DEPTH_TLS_SERVER_NAME");
      o.token_file = env("SM4DEPTH_TOKEN_FILE");
      o.names.tls = "SM4DEPTH_TLS=1";
      o.names.tls_ca = "SM4DEPTH_TLS_CA";
      o.names.tls_cert = "SM4DEPTH_TLS_CERT";
      o.names.tls_key = "SM4DEPTH_TLS_KEY";
      o.names.token_file = "SM4DEPTH_TOKEN_FILE";
      auto client = DepthClient::Create(o);
      if (!client.ok()) return client.status();
      return std::unique_ptr<DepthBackend>(std::move(*client));
    }
    EmbeddedOptions eo;
    if (absl::StartsWith(weights, "random:")) {
      eo.random_weights = weights.substr(7);
      // "random:" alone said "give exactly one of a checkpoint and random weights".
      if (eo.random_weights.empty()) {
        return absl::InvalidArgumentError(
            "weights random: names no variant (give random:VARIANT[:SEED], e.g. random:tiny)");
      }
    } else if (!weights.empty()) {
      eo.checkpoint = weights;
    } else if (const char* env = std::getenv("SM4DEPTH_CHECKPOINT"); env && *env) {
      eo.checkpoint = env;
    } else {
      return absl::InvalidArgumentError(
          "no weights: set the weights parameter (a checkpoint, or random:VARIANT) or "
          "SM4DEPTH_CHECKPOINT, or a server");
    }
    auto backend = CreateEmbeddedBackend(eo);
    if (backend.ok()) {
      auto info = (*backend)->Describe();
      if (info.ok() && info->random_weights) {
        std::cerr << "sm4depth frei0r: in process with a randomly initialised network ("
                  << info->weights_source << "): the depth values are meaningless\n";
      }
    }
    return backend;
  }
};

class DepthFilter {
 public:
  // stabilize's default is SM4DEPTH_FREI0R_STABILIZE (unset: off), for hosts without a panel
  // (Shotcut's entry); a host that sets the parameter overrides it.
  DepthFilter(unsigned width, unsigned height) : width_(width), height_(height) {
    auto on = EnvBool("SM4DEPTH_FREI0R_STABILIZE", "stable video depth", false);
    if (on.ok()) {
      stabilize_ = *on;
    } else {
      env_error_ = on.status();
    }
  }
  ~DepthFilter() { DropSession(); }

  void SetParam(int index, f0r_param_t param) {
    std::lock_guard<std::mutex> lock(mu_);
    switch (index) {
      case 0:
      case 1:
      case 5: {
        const char* s = *static_cast<f0r_param_string*>(param);
        std::string value = s ? s : "";
        std::string& target = index == 0 ? server_ : index == 1 ? weights_ : output_;
        if (value == target) return;
        target = value;
        if (index != 5) {  // another back end from the next frame on
          DropSession();
          backend_.reset();
        }
        return;
      }
      // As given: a value outside [0, 1] is an error Render names (60 for 60 degrees was
      // clamped to 1, 160 degrees, without a word).
      case 2: hfov_ = *static_cast<f0r_param_double*>(param); return;
      case 3: near_ = *static_cast<f0r_param_double*>(param); return;
      case 4: far_ = *static_cast<f0r_param_double*>(param); return;
      case 6: {
        const bool on = *static_cast<f0r_param_bool*>(param) > 0.5;
        env_error_ = absl::OkStatus();  // the host's value, not the environment's
        if (on == stabilize_) return;
        stabilize_ = on;
        DropSession();  // the stabiliser's state is the session's: a fresh one either way
        return;
      }
      default: return;
    }
  }

  void GetParam(int index, f0r_param_t param) {
    std::lock_guard<std::mutex> lock(mu_);
    switch (index) {
      case 0: *static_cast<f0r_param_string*>(param) = const_cast<char*>(server_.c_str()); return;
      case 1: *static_cast<f0r_param_string*>(param) = const_cast<char*>(weights_.c_str()); return;
      case 5: *static_cast<f0r_param_string*>(param) = const_cast<char*>(output_.c_str()); return;
      case 2: *static_cast<f0r_param_double*>(param) = hfov_; return;
      case 3: *static_cast<f0r_param_double*>(param) = near_; return;
      case 4: *static_cast<f0r_param_double*>(param) = far_; return;
      case 6: *static_cast<f0r_param_bool*>(param) = stabilize_ ? 1.0 : 0.0; return;
      default: return;
    }
  }

  void Update(double time, const uint32_t* in, uint32_t* out) {
    std::lock_guard<std::mutex> lock(mu_);
    const int w = static_cast<int>(width_), h = static_cast<int>(height_);
    cv::Mat input(h, w, CV_8UC4, const_cast<uint32_t*>(in));
    cv::Mat output(h, w, CV_8UC4, out);
    // A time the host could not give. TRAP: FFmpeg 5.1's frei0r filter copies a frame whose
    // rows are padded otherwise than its own buffer's (every width that is not a multiple of
    // 64: 720, 1440, 480 too), and the copy has no pts: it passes AV_NOPTS_VALUE x time base
    // (about -9.2e15 s). It was logged as "t=-9223372036854776.000 s"; now the frame is named
    // by its number, and the stabiliser takes it for the previous frame's time (a step of 0,
    // never a gap).
    const bool timed = std::isfinite(time) && std::abs(time) < 1e9;
    const std::string when =
        timed ? absl::StrFormat("t=%.3f s", time)
              : absl::StrFormat("frame %d (the host gave no time)", updates_);
    ++updates_;
    absl::Status status;
    try {
      status = Render(timed ? std::optional<double>(time) : std::nullopt, input, &output);
    } catch (const std::exception& e) {  // never into the host
      status = absl::InternalError(e.what());
    }
    if (!status.ok()) {
      RenderNoDepth(&output);
      // The library's hint for a raw frame over the server's message limit is for programs
      // that can send it PNG-encoded; a host's user cannot (and the FLOAT32 answer, 4 bytes a
      // pixel, is over the limit before a 3-byte raw frame is): the server's limit is the fix.
      status = absl::Status(status.code(), absl::StrReplaceAll(status.message(),
                                                               {{"send it PNG-encoded, or ", ""}}));
      if (failures_++ == 0) {
        std::cerr << absl::StrFormat(
            "sm4depth frei0r: no depth from %s on: %s (transparent black frames until it "
            "recovers)\n",
            when, status.message());
      }
    } else if (failures_ > 0) {
      std::cerr << absl::StrFormat("sm4depth frei0r: depth again at %s after %d frames "
                                   "without\n",
                                   when, failures_);
      failures_ = 0;
    }
  }

 private:
  absl::Status Render(std::optional<double> time, const cv::Mat& input, cv::Mat* output) {
    if (width_ == 0 || height_ == 0) return absl::InvalidArgumentError("empty frame");
    if (!env_error_.ok()) return env_error_;
    for (int i : {2, 3, 4}) {
      const double v = i == 2 ? hfov_ : i == 3 ? near_ : far_;
      if (!(v >= 0 && v <= 1)) {
        return absl::InvalidArgumentError(absl::StrFormat(
            "%s must be in frei0r's [0, 1], got %g (%s)", kParams[i].name, v,
            kParams[i].explanation));
      }
    }
    // Empty is the default, as for server and weights (it was an error).
    auto style = ParseMatteStyle(output_.empty() ? "grey" : output_);
    if (!style.ok()) return style.status();
    const double near_m = 10.0 * near_, far_m = 200.0 * far_;
    if (!(near_m > 0) || !(far_m > near_m)) {
      return absl::InvalidArgumentError(
          absl::StrFormat("near (%.2f m) must be positive and below far (%.2f m)", near_m, far_m));
    }
    auto result = Estimate(time, input);
    if (!result.ok()) return result.status();
    RenderMatte(result->depth, input, *style, near_m, far_m, output);
    return absl::OkStatus();
  }

  absl::StatusOr<DepthResult> Estimate(std::optional<double> time, const cv::Mat& input) {
    const auto timeout = EnvMillis("SM4DEPTH_FREI0R_TIMEOUT_MS", 30000);
    if (!timeout.ok()) return timeout.status();
    if (!session_) {
      if (!backend_) {
        // Empty parameters fall back to the environment (hosts without a UI for them, e.g. a
        // Shotcut filter without a panel): SM4DEPTH_SERVER, then SM4DEPTH_CHECKPOINT.
        std::string server = server_;
        if (server.empty() && weights_.empty()) {
          if (const char* env = std::getenv("SM4DEPTH_SERVER"); env && *env) server = env;
        }
        auto backend = BackendCache::Get(server, weights_);
        if (!backend.ok()) return backend.status();
        backend_ = *backend;
      }
      SessionOptions so;
      so.window = 1;
      // Both parts, with the library's defaults (what `sm4depth video --stabilize` does). The
      // frames are this instance's, in the order the host renders them: a host that spreads a
      // clip over several instances (threads) gives each its own history.
      if (stabilize_) so.request.stabilize = StabilizerOptions{};
      auto session = backend_->OpenSession(so);
      if (!session.ok()) return session.status();
      session_ = std::move(*session);
    }
    const double hfov = (20.0 + 140.0 * hfov_) * kPi / 180.0;
    const double f = width_ / 2.0 / std::tan(hfov / 2.0);
    DepthFrame frame;
    cv::cvtColor(input, frame.image, cv::COLOR_RGBA2BGR);  // lossless: raw pixels on the wire
    frame.intrinsics = Intrinsics(f, f);
    frame.index = frames_++;
    // A time the host could not give (Update) is the previous frame's.
    if (time) last_timestamp_us_ = static_cast<int64_t>(std::llround(*time * 1e6));
    frame.timestamp_us = last_timestamp_us_;
    auto sent = session_->Send(frame, SendMode::kNoWait);
    if (!sent.ok()) {
      DropSession();
      return sent.status();
    }
    std::optional<DepthResult> r = session_->Next(*timeout);
    if (!r) {
      DropSession();  // the next frame starts a new session rather than wait on this one
      return absl::DeadlineExceededError(
          absl::StrFormat("no depth within %g s", timeout->count() / 1000.0));  // 0.05, not 0.1
    }
    if (!r->ok()) {
      // A frame's own error keeps the session; a session that cannot go on is replaced.
      if (absl::IsUnavailable(r->status) || absl::IsCancelled(r->status)) DropSession();
      return r->status;
    }
    return std::move(*r);
  }

  void DropSession() {
    if (!session_) return;
    session_->Cancel();
    session_.reset();
  }

  const unsigned width_, height_;
  std::mutex mu_;  // frei0r gives an instance to one thread at a time; this holds regardless
  std::string server_;
  std::string weights_;
  double hfov_ = (60.0 - 20.0) / 140.0;
  double near_ = 0.5 / 10.0;
  double far_ = 80.0 / 200.0;
  std::string output_ = "grey";
  bool stabilize_ = false;
  absl::Status env_error_;  // a bad SM4DEPTH_FREI0R_STABILIZE, until the host sets stabilize
  std::shared_ptr<DepthBackend> backend_;
  std::unique_ptr<DepthSession> session_;
  int64_t frames_ = 0;   // sent
  int64_t updates_ = 0;  // rendered, failed or not
  int64_t last_timestamp_us_ = 0;  // of the last frame whose time the host gave
  int failures_ = 0;  // frames without depth in the current burst
};

}  // namespace
}  // namespace sm4depth::frei0r_plugin

using sm4depth::frei0r_plugin::DepthFilter;
using sm4depth::frei0r_plugin::kParamCount;
using sm4depth::frei0r_plugin::kParams;

SM4DEPTH_EXPORT int f0r_init() {
  // A failure is one line per burst (DepthFilter::Update); gRPC's own lines, one per reconnect,
  // would bury it in the host's log. The setting is the process's: the hosts this is for
  // (FFmpeg, MLT, Kdenlive, Shotcut) use no gRPC of their own. GRPC_VERBOSITY brings them back.
  sm4depth::DropGrpcLogLinesUnlessAsked();
  return 1;
}

SM4DEPTH_EXPORT void f0r_deinit() { sm4depth::frei0r_plugin::BackendCache::Clear(); }

SM4DEPTH_EXPORT void f0r_get_plugin_info(f0r_plugin_info_t* info) {
  info->name = "sm4depth";
  info->author = "sm4depth (SM4Depth: Liu, Xue et al., ACM MM 2024)";
  info->plugin_type = F0R_PLUGIN_TYPE_FILTER;
  info->color_model = F0R_COLOR_MODEL_RGBA8888;
  info->frei0r_version = FREI0R_MAJOR_VERSION;
  info->major_version = 0;
  info->minor_version = 1;
  info->num_params = kParamCount;
  info->explanation = sm4depth::frei0r_plugin::kExplanation;
}

SM4DEPTH_EXPORT void f0r_get_param_info(f0r_param_info_t* info, int index) {
  if (index < 0 || index >= kParamCount) return;
  info->name = kParams[index].name;
  info->type = kParams[index].type;
  info->explanation = kParams[index].explanation;
}

SM4DEPTH_EXPORT f0r_instance_t f0r_construct(unsigned int width, unsigned int height) {
  try {
    return new DepthFilter(width, height);
  } catch (...) {
    return nullptr;
  }
}

SM4DEPTH_EXPORT void f0r_destruct(f0r_instance_t instance) {
  delete static_cast<DepthFilter*>(instance);
}

SM4DEPTH_EXPORT void f0r_set_param_value(f0r_instance_t instance, f0r_param_t param, int index) {
  if (instance && param) static_cast<DepthFilter*>(instance)->SetParam(index, param);
}

SM4DEPTH_EXPORT void f0r_get_param_value(f0r_instance_t instance, f0r_param_t param, int index) {
  if (instance && param) static_cast<DepthFilter*>(instance)->GetParam(index, param);
}

namespace {

// The frame's time in seconds, as frei0r defines it.
// TRAP: FFmpeg's frei0r filter passes milliseconds (pts x time base x 1000); MLT (Kdenlive,
// Shotcut) passes seconds. Taken as seconds, FFmpeg's made the stabiliser's 1 s gap 1 ms (a
// 0.5 s pause reset it) and the log said t=7000 s for 7 s. Told apart by who calls: the shared
// object the call returns to (FFmpeg's libavfilter, or another host).
double HostSeconds(double time, const void* caller) {
  Dl_info info{};
  const bool from_libavfilter = ::dladdr(caller, &info) != 0 && info.dli_fname != nullptr &&
                                absl::StrContains(info.dli_fname, "libavfilter");
  return from_libavfilter ? time / 1000.0 : time;
}

}  // namespace

SM4DEPTH_EXPORT void f0r_update(f0r_instance_t instance, double time, const uint32_t* inframe,
                                uint32_t* outframe) {
  if (!instance || !inframe || !outframe) return;
  static_cast<DepthFilter*>(instance)->Update(HostSeconds(time, __builtin_return_address(0)),
                                              inframe, outframe);
}

SM4DEPTH_EXPORT void f0r_update2(f0r_instance_t instance, double time, const uint32_t* inframe1,
                                 const uint32_t*, const uint32_t*, uint32_t* outframe) {
  if (!instance || !inframe1 || !outframe) return;
  static_cast<DepthFilter*>(instance)->Update(HostSeconds(time, __builtin_return_address(0)),
                                              inframe1, outframe);
}
