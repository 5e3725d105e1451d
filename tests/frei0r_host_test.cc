// The frei0r filter in the hosts it is for: FFmpeg (-vf frei0r) through a live server and in
// process, its grey matte against offline infer on the frame as FFmpeg decodes it, melt (MLT:
// Kdenlive's and Shotcut's engine), and a server that dies mid-render.
#include <dirent.h>
#include <fcntl.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>

#include <chrono>
#include <cmath>
#include <fstream>
#include <thread>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "server_process.h"
#include "service_test_support.h"
#include "sm4depth/depth_encoding.h"
#include "test_support.h"

extern char** environ;

namespace sm4depth {
namespace {

const std::string kVideo = "/usr/share/doc/opencv-doc/examples/data/vtest.avi";

#define REQUIRE_HOST(binary)                                                         \
  if (testing::RunCommand("command -v " binary, nullptr) != 0) {                     \
    GTEST_SKIP() << binary " is not installed (scripts/install-deps.sh installs it)"; \
  }                                                                                  \
  if (!std::ifstream(kVideo).good()) GTEST_SKIP() << kVideo << " missing (opencv-doc)"

// frei0r parameters for FFmpeg: '|' between them; ':' escaped twice (once for the filter graph,
// once for the filter's options).
std::string FilterParams(const std::string& server, const std::string& weights) {
  auto escape = [](std::string s) {
    std::string out;
    for (char c : s) {
      if (c == ':') out += "\\\\\\:";
      else out += c;
    }
    return out;
  };
  return "frei0r=filter_name=sm4depth:filter_params=" + escape(server) + "|" + escape(weights) +
         "|0.2857142857142857|0.05|0.4|grey|n";
}

std::string Ffmpeg(const std::string& args) {
  return "env FREI0R_PATH=" + std::string(SM4DEPTH_FREI0R_DIR) +
         " ffmpeg -nostdin -hide_banner -loglevel error -y " + args;
}

std::vector<std::string> Pngs(const std::string& dir) {
  std::vector<std::string> names;
  if (DIR* d = ::opendir(dir.c_str())) {
    while (dirent* e = ::readdir(d)) {
      std::string n = e->d_name;
      if (n.size() > 4 && n.substr(n.size() - 4) == ".png") names.push_back(dir + "/" + n);
    }
    ::closedir(d);
  }
  std::sort(names.begin(), names.end());
  return names;
}

double OkFrames(int metrics_port) {
  return testing::ScrapeMetrics(metrics_port)["sm4depth_frames_total{status=\"ok\"}"];
}

TEST(Frei0rFFmpeg, WritesEveryFrameThroughALiveServerAndInProcess) {
  REQUIRE_HOST("ffmpeg");
  testing::ServerProcess server({"--random-weights", "tiny:11"}, "frei0r");
  ASSERT_TRUE(server.ok()) << server.log();
  const std::string dir = testing::MakeTempDir("ffmpeg-frei0r");
  std::string out;
  ASSERT_EQ(testing::RunCommand(Ffmpeg("-i " + kVideo + " -frames:v 6 -vf '" +
                                       FilterParams(server.address(), "") +
                                       "' -fps_mode passthrough -pix_fmt rgba " + dir +
                                       "/s%03d.png"),
                                &out),
            0)
      << out;
  EXPECT_EQ(Pngs(dir).size(), 6u);
  EXPECT_EQ(OkFrames(server.metrics_port()), 6) << "the server computed every frame";
  for (const std::string& png : Pngs(dir)) {
    cv::Mat m = cv::imread(png, cv::IMREAD_UNCHANGED);
    ASSERT_EQ(m.type(), CV_8UC4) << png;
    std::vector<cv::Mat> ch;
    cv::split(m, ch);
    EXPECT_GT(cv::countNonZero(ch[3]), m.total() / 4) << png << " has depth";
  }
  const std::string local = dir + "/local";
  ASSERT_EQ(testing::RunCommand("mkdir -p " + local, nullptr), 0);
  ASSERT_EQ(testing::RunCommand(Ffmpeg("-i " + kVideo + " -frames:v 6 -vf '" +
                                       FilterParams("", "random:tiny:11") +
                                       "' -fps_mode passthrough -pix_fmt rgba " + local +
                                       "/l%03d.png"),
                                &out),
            0)
      << out;
  ASSERT_EQ(Pngs(local).size(), 6u);
  EXPECT_EQ(OkFrames(server.metrics_port()), 6) << "in process: the server saw nothing more";
  // The same weights give the same mattes either way.
  cv::Mat a = cv::imread(Pngs(dir)[5], cv::IMREAD_UNCHANGED);
  cv::Mat b = cv::imread(Pngs(local)[5], cv::IMREAD_UNCHANGED);
  cv::Mat diff;
  cv::absdiff(a, b, diff);
  double max_level = 0;
  cv::minMaxLoc(diff.reshape(1), nullptr, &max_level);
  EXPECT_LE(max_level, 1);
}

// A raw frame over the server's message limit: one line that names the server's limit, not the
// library's hint to send it PNG-encoded, which a host's user cannot do (an 8K frame, 99.5 MB
// raw, through a server on its default 64 MiB). Here a 1 MiB limit and vtest's 768 x 576
// frames (1.3 MB raw).
TEST(Frei0rFFmpeg, AFrameOverTheServersMessageLimitNamesTheServersLimit) {
  REQUIRE_HOST("ffmpeg");
  testing::ServerProcess small({"--random-weights", "tiny:11", "--max-message-bytes", "1048576"},
                               "frei0r-small");
  ASSERT_TRUE(small.ok()) << small.log();
  const std::string dir = testing::MakeTempDir("ffmpeg-limit");
  std::string out;
  ASSERT_EQ(testing::RunCommand(Ffmpeg("-i " + kVideo + " -frames:v 3 -vf '" +
                                       FilterParams(small.address(), "") +
                                       "' -fps_mode passthrough -pix_fmt rgba " + dir +
                                       "/f%03d.png"),
                                &out),
            0)
      << out;
  EXPECT_EQ(std::count(out.begin(), out.end(), '\n'), 1) << out;
  EXPECT_NE(out.find("over the server's 1048576-byte message limit (raise --max-message-bytes "
                     "on the server"),
            std::string::npos)
      << out;
  EXPECT_EQ(out.find("PNG"), std::string::npos) << out;
}

TEST(Frei0rFFmpeg, GreyMatteIsTheMappingOfOfflineInferOnTheDecodedFrame) {
  REQUIRE_HOST("ffmpeg");
  const std::string dir = testing::MakeTempDir("ffmpeg-grey");
  std::string out;
  // The frames as FFmpeg decodes them (passthrough: no duplicated or dropped frames), and the
  // filter's output for the same frames.
  ASSERT_EQ(testing::RunCommand(Ffmpeg("-i " + kVideo + " -frames:v 4 -fps_mode passthrough "
                                       "-pix_fmt rgba " + dir + "/in%03d.png"),
                                &out),
            0)
      << out;
  ASSERT_EQ(testing::RunCommand(Ffmpeg("-i " + kVideo + " -frames:v 4 -vf '" +
                                       FilterParams("", "random:tiny:11") +
                                       "' -fps_mode passthrough -pix_fmt rgba " + dir +
                                       "/out%03d.png"),
                                &out),
            0)
      << out;
  const double f = 768 / 2.0 / std::tan(60.0 / 2 * M_PI / 180);  // hfov 60 degrees
  const double near_m = 0.5, far_m = 80;
  for (const char* n : {"001", "004"}) {
    cv::Mat rgba = cv::imread(dir + "/in" + n + ".png", cv::IMREAD_UNCHANGED);
    ASSERT_FALSE(rgba.empty());
    cv::Mat bgr;
    cv::cvtColor(rgba, bgr, cv::COLOR_BGRA2BGR);  // imread gives BGRA
    ASSERT_TRUE(cv::imwrite(dir + "/rgb" + n + ".png", bgr));
    ASSERT_EQ(testing::RunCommand(testing::BinaryDir() + "/sm4depth infer --random-weights "
                                  "tiny:11 --image " + dir + "/rgb" + n + ".png --fx " +
                                  std::to_string(f) + " --fy " + std::to_string(f) + " --out " +
                                  dir + "/d" + n + ".exr",
                                  &out),
              0)
        << out;
    auto depth = ReadDepthFile(dir + "/d" + n + ".exr");
    ASSERT_TRUE(depth.ok());
    cv::Mat matte = cv::imread(dir + "/out" + n + ".png", cv::IMREAD_UNCHANGED);
    ASSERT_EQ(matte.size(), depth->size());
    double sum = 0;
    int64_t count = 0, alpha_mismatch = 0;
    for (int y = 0; y < matte.rows; ++y) {
      for (int x = 0; x < matte.cols; ++x) {
        const float d = depth->at<float>(y, x);
        const cv::Vec4b px = matte.at<cv::Vec4b>(y, x);
        if (!(d > 0)) {
          alpha_mismatch += px != cv::Vec4b(0, 0, 0, 0);
          continue;
        }
        const double t = (1.0 / d - 1.0 / far_m) / (1.0 / near_m - 1.0 / far_m);
        const double level = std::round(255 * std::clamp(t, 0.0, 1.0));
        alpha_mismatch += px[3] != 255 || px[0] != px[1] || px[1] != px[2];
        sum += std::abs(px[0] - level);
        ++count;
      }
    }
    ASSERT_GT(count, 0);
    EXPECT_LE(sum / count, 1.0) << "mean absolute difference in levels, frame " << n;
    EXPECT_EQ(alpha_mismatch, 0) << "transparent exactly where there is no depth";
  }
}

TEST(Frei0rMelt, RendersNFramesToAFile) {
  REQUIRE_HOST("melt");
  const std::string dir = testing::MakeTempDir("melt");
  std::string out;
  ASSERT_EQ(testing::RunCommand("env FREI0R_PATH=" + std::string(SM4DEPTH_FREI0R_DIR) +
                                    " melt -quiet " + kVideo +
                                    " out=7 -filter frei0r.sm4depth weights=random:tiny:11 "
                                    "output=colour -consumer avformat:" + dir +
                                    "/melt.mp4 vcodec=libx264",
                                &out),
            0)
      << out;
  cv::VideoCapture cap(dir + "/melt.mp4", cv::CAP_FFMPEG);
  ASSERT_TRUE(cap.isOpened()) << out;
  int frames = 0;
  cv::Mat f;
  while (cap.read(f)) ++frames;
  EXPECT_EQ(frames, 8) << "out=7: frames 0..7";
}

// FFmpeg unloads and loads the plugin again for -filter_complex (and for a -vf graph rebuilt
// at a resolution change): it aborted there ("File already exists in database" from protobuf)
// and the render was lost.
TEST(Frei0rFFmpeg, RendersInAFilterComplexAndAcrossAResolutionChange) {
  REQUIRE_HOST("ffmpeg");
  const std::string dir = testing::MakeTempDir("ffmpeg-complex");
  const std::string filter = FilterParams("", "random:tiny:11");
  std::string out;
  ASSERT_EQ(testing::RunCommand(Ffmpeg("-i " + kVideo + " -frames:v 2 -filter_complex '" +
                                       filter + "' -fps_mode passthrough -pix_fmt rgba " + dir +
                                       "/c%03d.png"),
                                &out),
            0)
      << out;
  EXPECT_EQ(Pngs(dir).size(), 2u);
  // Two sizes one after the other through a pipe: the graph is rebuilt between them.
  ASSERT_EQ(testing::RunCommand(
                "cd " + dir + " && for s in 160x120 320x240; do ffmpeg -nostdin -hide_banner "
                "-loglevel error -y -i " + kVideo + " -frames:v 2 -s $s -c:v mpeg2video -f "
                "mpegts $s.ts || exit 1; done",
                nullptr),
            0);
  out.clear();
  const int code = testing::RunCommand(
      "cat " + dir + "/160x120.ts " + dir + "/320x240.ts | " +
          Ffmpeg("-f mpegts -i - -vf '" + filter + "' -fps_mode passthrough -f null -"),
      &out);
  EXPECT_EQ(code, 0) << out;
  EXPECT_EQ(out.find("already exists"), std::string::npos) << out;
}

// FFmpeg passes milliseconds where frei0r says seconds: the plugin's times are seconds (it
// logged t=7000 s for 7 s, and the stabiliser's 1 s gap was 1 ms). A double outside frei0r's
// 0..1 is named in one line (60 meant as degrees was clamped to 160 degrees without a word).
TEST(Frei0rFFmpeg, TimesAreSecondsAndParametersOutOfRangeAreNamed) {
  REQUIRE_HOST("ffmpeg");
  std::string out;
  const int code = testing::RunCommand(
      Ffmpeg("-i " + kVideo + " -frames:v 3 -vf 'setpts=PTS+7/TB,"
             "frei0r=filter_name=sm4depth:filter_params=|random\\\\\\:tiny\\\\\\:11|60|0.05|0.4|"
             "grey|n' -f null -"),
      &out);
  EXPECT_EQ(code, 0) << out;
  EXPECT_NE(out.find("sm4depth frei0r: no depth from t=7.000 s on: hfov must be in frei0r's "
                     "[0, 1], got 60 ("),
            std::string::npos)
      << out;
  // At 720 wide (not a multiple of 64) FFmpeg 5.1 copies each frame and gives the copy no time
  // (AV_NOPTS_VALUE): the frame is named by its number. It was "t=-9223372036854776.000 s".
  // (An FFmpeg that keeps the time here gives t=7.000 s, right too.)
  out.clear();
  EXPECT_EQ(testing::RunCommand(
                Ffmpeg("-i " + kVideo + " -frames:v 3 -vf 'scale=720:528,setpts=PTS+7/TB,"
                       "frei0r=filter_name=sm4depth:filter_params=|random\\\\\\:tiny\\\\\\:11|60|"
                       "0.05|0.4|grey|n' -f null -"),
                &out),
            0)
      << out;
  EXPECT_TRUE(out.find("sm4depth frei0r: no depth from frame 0 (the host gave no time) on: hfov "
                       "must be in") != std::string::npos ||
              out.find("sm4depth frei0r: no depth from t=7.000 s on: hfov must be in") !=
                  std::string::npos)
      << out;
  EXPECT_EQ(out.find("t=-"), std::string::npos) << out;
}

// A host passes no flags: TLS and the token come from the environment, and an error names the
// variable to set, not the CLI's flag, on the plugin's one line per burst with no gRPC lines.
TEST(Frei0rFFmpeg, TakesTlsFromTheEnvironmentAndNamesItsVariablesInErrors) {
  REQUIRE_HOST("ffmpeg");
  const std::string dir = testing::MakeTempDir("ffmpeg-tls");
  const std::string certs = dir + "/certs";
  ASSERT_EQ(testing::RunCommand("bash " + std::string(SM4DEPTH_SOURCE_DIR) +
                                    "/scripts/make-dev-certs.sh " + certs + " >/dev/null 2>&1",
                                nullptr),
            0);
  testing::ServerProcess server({"--random-weights", "tiny:11", "--tls-cert",
                                 certs + "/server.pem", "--tls-key", certs + "/server.key"},
                                "frei0r-tls");
  ASSERT_TRUE(server.ok()) << server.log();
  int run = 0;
  std::string address = server.address();
  // Three frames with ENV; their depth pixels (alpha > 0) and what FFmpeg printed.
  auto render = [&](const std::string& env, std::string* log) {
    const std::string out = dir + "/r" + std::to_string(++run);
    EXPECT_EQ(testing::RunCommand("mkdir -p " + out, nullptr), 0);
    log->clear();
    EXPECT_EQ(testing::RunCommand("env SM4DEPTH_FREI0R_CONNECT_TIMEOUT_MS=1000 " + env + " " +
                                      Ffmpeg("-i " + kVideo + " -frames:v 3 -vf '" +
                                             FilterParams(address, "") +
                                             "' -fps_mode passthrough -pix_fmt rgba " + out +
                                             "/f%03d.png 2>&1"),
                                  log),
              0)
        << *log;
    int depth = 0;
    for (const std::string& png : Pngs(out)) {
      std::vector<cv::Mat> ch;
      cv::split(cv::imread(png, cv::IMREAD_UNCHANGED), ch);
      if (ch.size() == 4) depth += cv::countNonZero(ch[3]);
    }
    EXPECT_EQ(Pngs(out).size(), 3u) << *log;
    return depth;
  };
  std::string log;
  EXPECT_GT(render("SM4DEPTH_TLS_CA=" + certs + "/ca.pem", &log), 0) << log;
  EXPECT_EQ(log, "");
  // Each failure: black frames, one line (no "E1217 ... ssl_transport_security.cc" lines), the
  // variable named.
  const std::vector<std::pair<std::string, std::string>> cases = {
      {"", "a TLS server closes plain-text connections: give SM4DEPTH_TLS_CA (or "
           "SM4DEPTH_TLS=1 for the system's roots)"},
      {"SM4DEPTH_TLS=1", "not signed by the system's roots: give SM4DEPTH_TLS_CA"},
      {"SM4DEPTH_TLS=maybe", "SM4DEPTH_TLS must be 1 (TLS with the system's roots) or 0, got "
                             "'maybe'"},
      {"SM4DEPTH_TLS_CA=" + certs + "/server.key",
       "SM4DEPTH_TLS_CA " + certs + "/server.key: no PEM certificate in it"},
      {"SM4DEPTH_TOKEN_FILE=" + certs + "/ca.pem", "SM4DEPTH_TOKEN_FILE " + certs + "/ca.pem"},
  };
  for (const auto& [env, says] : cases) {
    EXPECT_EQ(render(env, &log), 0) << env << ": " << log;
    EXPECT_EQ(std::count(log.begin(), log.end(), '\n'), 1) << env << ": " << log;
    EXPECT_NE(log.find(says), std::string::npos) << env << ": " << log;
    EXPECT_EQ(log.find("--tls"), std::string::npos) << env << ": " << log;
  }
  // SM4DEPTH_TLS takes the usual spellings of yes; the CA then still has to be given.
  EXPECT_EQ(render("SM4DEPTH_TLS=true", &log), 0);
  EXPECT_NE(log.find("not signed by the system's roots"), std::string::npos) << log;
  // A server that needs a token, given none: the variable that gives one is named (the
  // server's refusal named the CLI's --token-file).
  const std::string tokens = dir + "/tokens";
  std::ofstream(tokens) << "s3cret-token\n";
  testing::ServerProcess token_server({"--random-weights", "tiny:11", "--tls-cert",
                                       certs + "/server.pem", "--tls-key", certs + "/server.key",
                                       "--auth-token-file", tokens},
                                      "frei0r-token");
  ASSERT_TRUE(token_server.ok()) << token_server.log();
  address = token_server.address();
  const std::string ca = "SM4DEPTH_TLS_CA=" + certs + "/ca.pem";
  EXPECT_EQ(render(ca, &log), 0) << log;
  EXPECT_EQ(std::count(log.begin(), log.end(), '\n'), 1) << log;
  EXPECT_NE(log.find("this server needs 'authorization: Bearer <token>': give one with "
                     "SM4DEPTH_TOKEN_FILE"),
            std::string::npos)
      << log;
  EXPECT_EQ(log.find("--token-file"), std::string::npos) << log;
  EXPECT_GT(render(ca + " SM4DEPTH_TOKEN_FILE=" + tokens, &log), 0) << log;
  EXPECT_EQ(log, "");
}

TEST(Frei0rFFmpeg, ServerKilledMidRenderStillFinishesWithBlackFramesAndExitsZero) {
  REQUIRE_HOST("ffmpeg");
  testing::ServerProcess server({"--random-weights", "tiny:11"}, "frei0r-kill");
  ASSERT_TRUE(server.ok()) << server.log();
  const std::string dir = testing::MakeTempDir("ffmpeg-kill");
  const std::string log = dir + "/ffmpeg.log";
  std::vector<std::string> args = {"ffmpeg", "-nostdin", "-hide_banner", "-loglevel", "error",
                                   "-i", kVideo, "-frames:v", "10", "-vf",
                                   FilterParams(server.address(), ""), "-fps_mode",
                                   "passthrough", "-pix_fmt", "rgba", dir + "/k%03d.png"};
  // No shell here: the filter string reaches FFmpeg as the single-quoted one above does.
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  argv.push_back(nullptr);
  std::vector<std::string> env_strings = {"FREI0R_PATH=" + std::string(SM4DEPTH_FREI0R_DIR),
                                          "SM4DEPTH_FREI0R_CONNECT_TIMEOUT_MS=1000",
                                          "SM4DEPTH_FREI0R_TIMEOUT_MS=10000"};
  for (char** e = environ; *e; ++e) env_strings.push_back(*e);
  std::vector<char*> envp;
  for (auto& e : env_strings) envp.push_back(e.data());
  envp.push_back(nullptr);
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_addopen(&actions, 2, log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  pid_t pid = 0;
  ASSERT_EQ(posix_spawnp(&pid, "ffmpeg", &actions, nullptr, argv.data(), envp.data()), 0);
  posix_spawn_file_actions_destroy(&actions);
  ASSERT_TRUE(testing::WaitForCondition([&] { return Pngs(dir).size() >= 3; },
                                        std::chrono::seconds(60)))
      << testing::ReadFileBytes(log);
  server.Stop(SIGKILL);
  const auto t0 = std::chrono::steady_clock::now();
  int status = 0;
  bool exited = testing::WaitForCondition(
      [&] { return ::waitpid(pid, &status, WNOHANG) == pid; }, std::chrono::seconds(150));
  if (!exited) {
    ::kill(pid, SIGKILL);
    ::waitpid(pid, &status, 0);
  }
  ASSERT_TRUE(exited) << "FFmpeg hung after the server died";
  ASSERT_TRUE(WIFEXITED(status)) << "FFmpeg crashed: signal " << WTERMSIG(status);
  EXPECT_EQ(WEXITSTATUS(status), 0) << testing::ReadFileBytes(log);
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(10 * 10))
      << "no frame waits past its deadline";
  const auto pngs = Pngs(dir);
  ASSERT_EQ(pngs.size(), 10u);
  cv::Mat last = cv::imread(pngs.back(), cv::IMREAD_UNCHANGED);
  ASSERT_EQ(last.type(), CV_8UC4);
  EXPECT_EQ(cv::countNonZero(last.reshape(1)), 0) << "transparent black without depth";
  const std::string text = testing::ReadFileBytes(log);
  size_t bursts = 0;
  for (size_t at = text.find("no depth from"); at != std::string::npos;
       at = text.find("no depth from", at + 1)) {
    ++bursts;
  }
  EXPECT_EQ(bursts, 1u) << "one line per failure burst:\n" << text;
}

}  // namespace
}  // namespace sm4depth
