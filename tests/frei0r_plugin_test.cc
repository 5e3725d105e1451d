// The frei0r filter loaded as a host loads it (dlopen): its info and parameters, the depth
// matte, two instances on two threads, and transparent black frames with one log line per
// failure burst when there is no depth to be had.
#include <dlfcn.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <fstream>
#include <map>
#include <regex>
#include <string>
#include <thread>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

extern "C" {
#include <frei0r.h>
}

#include <opencv2/imgcodecs.hpp>
#include <opencv2/videoio.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "depth_matte.h"
#include "sm4depth/depth_encoding.h"
#include "test_support.h"

namespace sm4depth {
namespace {

using frei0r_plugin::InverseDepthLevel;
using frei0r_plugin::MatteStyle;

TEST(DepthMatte, GreyIsInverseDepthNearWhiteFarBlackAndTransparentWithoutDepth) {
  EXPECT_EQ(InverseDepthLevel(0.5f, 0.5, 80), 255);
  EXPECT_EQ(InverseDepthLevel(0.1f, 0.5, 80), 255);  // nearer than near: clamped
  EXPECT_EQ(InverseDepthLevel(80.f, 0.5, 80), 0);
  EXPECT_EQ(InverseDepthLevel(500.f, 0.5, 80), 0);
  const double t = (1 / 2.0 - 1 / 80.0) / (1 / 0.5 - 1 / 80.0);
  EXPECT_EQ(InverseDepthLevel(2.f, 0.5, 80), std::lround(255 * t));
  cv::Mat depth(2, 3, CV_32F, cv::Scalar(2.0f));
  depth.at<float>(0, 0) = 0;
  depth.at<float>(1, 2) = std::numeric_limits<float>::quiet_NaN();
  cv::Mat in(2, 3, CV_8UC4, cv::Scalar(9, 9, 9, 255)), out(2, 3, CV_8UC4);
  frei0r_plugin::RenderMatte(depth, in, MatteStyle::kGrey, 0.5, 80, &out);
  EXPECT_EQ(out.at<cv::Vec4b>(0, 0), cv::Vec4b(0, 0, 0, 0));
  EXPECT_EQ(out.at<cv::Vec4b>(1, 2), cv::Vec4b(0, 0, 0, 0));
  const uchar v = static_cast<uchar>(std::lround(255 * t));
  EXPECT_EQ(out.at<cv::Vec4b>(0, 1), cv::Vec4b(v, v, v, 255));
  frei0r_plugin::RenderMatte(depth, in, MatteStyle::kColour, 0.5, 80, &out);
  EXPECT_EQ(out.at<cv::Vec4b>(0, 0)[3], 0);
  EXPECT_EQ(out.at<cv::Vec4b>(0, 1)[3], 255);
  EXPECT_FALSE(frei0r_plugin::ParseMatteStyle("sepia").ok());
}

TEST(DepthMatte, SideBySideKeepsTheFrameSizeWithTheInputOnTheLeft) {
  cv::Mat depth(40, 60, CV_32F, cv::Scalar(3.0f));
  cv::Mat in(40, 60, CV_8UC4, cv::Scalar(200, 10, 10, 255)), out(40, 60, CV_8UC4);
  frei0r_plugin::RenderMatte(depth, in, MatteStyle::kSideBySide, 0.5, 80, &out);
  EXPECT_EQ(out.at<cv::Vec4b>(20, 10), cv::Vec4b(200, 10, 10, 255));
  EXPECT_NE(out.at<cv::Vec4b>(20, 45), cv::Vec4b(200, 10, 10, 255));
  EXPECT_EQ(out.at<cv::Vec4b>(20, 45)[3], 255);
  // Opaque everywhere: an input with alpha 76 kept it in the left half, and the colour half
  // had alpha 128 where valid and invalid pixels met.
  in.setTo(cv::Scalar(200, 10, 10, 76));
  depth(cv::Rect(0, 0, 60, 20)).setTo(0.0f);  // no depth in the top half
  frei0r_plugin::RenderMatte(depth, in, MatteStyle::kSideBySide, 0.5, 80, &out);
  std::vector<cv::Mat> channels;
  cv::split(out, channels);
  EXPECT_EQ(cv::countNonZero(channels[3] != 255), 0);
}

// The plugin, through its C entry points.
struct Plugin {
  void* handle = nullptr;
  decltype(&f0r_init) init;
  decltype(&f0r_get_plugin_info) info;
  decltype(&f0r_get_param_info) param_info;
  decltype(&f0r_construct) construct;
  decltype(&f0r_destruct) destruct;
  decltype(&f0r_set_param_value) set;
  decltype(&f0r_get_param_value) get;
  decltype(&f0r_update) update;

  Plugin() {
    handle = ::dlopen((std::string(SM4DEPTH_FREI0R_DIR) + "/sm4depth.so").c_str(),
                      RTLD_NOW | RTLD_LOCAL);
    EXPECT_NE(handle, nullptr) << ::dlerror();
    if (!handle) return;
    init = reinterpret_cast<decltype(init)>(::dlsym(handle, "f0r_init"));
    info = reinterpret_cast<decltype(info)>(::dlsym(handle, "f0r_get_plugin_info"));
    param_info = reinterpret_cast<decltype(param_info)>(::dlsym(handle, "f0r_get_param_info"));
    construct = reinterpret_cast<decltype(construct)>(::dlsym(handle, "f0r_construct"));
    destruct = reinterpret_cast<decltype(destruct)>(::dlsym(handle, "f0r_destruct"));
    set = reinterpret_cast<decltype(set)>(::dlsym(handle, "f0r_set_param_value"));
    get = reinterpret_cast<decltype(get)>(::dlsym(handle, "f0r_get_param_value"));
    update = reinterpret_cast<decltype(update)>(::dlsym(handle, "f0r_update"));
    EXPECT_TRUE(init && info && param_info && construct && destruct && set && get && update);
    EXPECT_EQ(init(), 1);
  }

  void SetString(f0r_instance_t i, int index, const std::string& value) {
    f0r_param_string s = const_cast<char*>(value.c_str());
    set(i, &s, index);
  }
};

Plugin& ThePlugin() {
  static Plugin* p = new Plugin();
  return *p;
}

cv::Mat TestFrameRgba(int w, int h) {
  cv::Mat bgr(h, w, CV_8UC3);
  cv::randu(bgr, 0, 255);
  cv::GaussianBlur(bgr, bgr, cv::Size(9, 9), 3);
  cv::Mat rgba;
  cv::cvtColor(bgr, rgba, cv::COLOR_BGR2RGBA);
  return rgba;
}

TEST(Frei0rPlugin, DescribesItselfAndItsParametersInOrder) {
  Plugin& p = ThePlugin();
  ASSERT_NE(p.handle, nullptr);
  f0r_plugin_info_t info{};
  p.info(&info);
  EXPECT_STREQ(info.name, "sm4depth");
  EXPECT_EQ(info.plugin_type, F0R_PLUGIN_TYPE_FILTER);
  EXPECT_EQ(info.color_model, F0R_COLOR_MODEL_RGBA8888);
  EXPECT_EQ(info.frei0r_version, FREI0R_MAJOR_VERSION);
  ASSERT_EQ(info.num_params, 7);
  EXPECT_NE(std::string(info.explanation).find("transparent black"), std::string::npos);
  const std::vector<std::pair<std::string, int>> expected = {
      {"server", F0R_PARAM_STRING}, {"weights", F0R_PARAM_STRING}, {"hfov", F0R_PARAM_DOUBLE},
      {"near", F0R_PARAM_DOUBLE},   {"far", F0R_PARAM_DOUBLE},     {"output", F0R_PARAM_STRING},
      {"stabilize", F0R_PARAM_BOOL}};
  for (int i = 0; i < 7; ++i) {
    f0r_param_info_t pi{};
    p.param_info(&pi, i);
    EXPECT_EQ(pi.name, expected[i].first);
    EXPECT_EQ(pi.type, expected[i].second);
    EXPECT_NE(pi.explanation, nullptr);
  }
  f0r_instance_t inst = p.construct(64, 48);
  ASSERT_NE(inst, nullptr);
  double v = -1;
  p.get(inst, &v, 2);
  EXPECT_NEAR(20 + 140 * v, 60, 1e-9) << "hfov default";
  p.get(inst, &v, 3);
  EXPECT_NEAR(10 * v, 0.5, 1e-9);
  p.get(inst, &v, 4);
  EXPECT_NEAR(200 * v, 80, 1e-9);
  f0r_param_string s = nullptr;
  p.get(inst, &s, 5);
  EXPECT_STREQ(s, "grey");
  double hfov = (90.0 - 20) / 140;
  p.set(inst, &hfov, 2);
  p.get(inst, &v, 2);
  EXPECT_DOUBLE_EQ(v, hfov);
  p.destruct(inst);
}

// Kdenlive's effect XML and Shotcut's metadata are read by the editors only, so nothing else
// would catch a parameter renamed, added or rescaled in the plugin and not there. Kdenlive's
// parameters are the plugin's, in order, each with a widget of its type; a constant's default
// and range, converted as Kdenlive converts (display = x * factor + offset), are the plugin's
// default and inside its [0, 1]; every list entry is a value the plugin renders.
TEST(Frei0rPlugin, TheEditorsDescriptionsMatchItsParameters) {
  Plugin& p = ThePlugin();
  ASSERT_NE(p.handle, nullptr);
  const std::string editors = std::string(SM4DEPTH_SOURCE_DIR) + "/client/frei0r/editors";
  const std::string xml = testing::ReadFileBytes(editors + "/kdenlive/frei0r_sm4depth.xml");
  ASSERT_FALSE(xml.empty());
  EXPECT_NE(xml.find("<effect tag=\"frei0r.sm4depth\" id=\"frei0r.sm4depth\">"),
            std::string::npos);
  const std::regex parameter(R"(<parameter\s+([^>]*)>)"), attribute(R"re((\w+)="([^"]*)")re");
  std::vector<std::map<std::string, std::string>> params;
  for (auto it = std::sregex_iterator(xml.begin(), xml.end(), parameter);
       it != std::sregex_iterator(); ++it) {
    const std::string attrs = (*it)[1];
    std::map<std::string, std::string>& a = params.emplace_back();
    for (auto at = std::sregex_iterator(attrs.begin(), attrs.end(), attribute);
         at != std::sregex_iterator(); ++at) {
      a[(*at)[1]] = (*at)[2];
    }
  }
  size_t closed = 0;
  for (size_t at = xml.find("</parameter>"); at != std::string::npos;
       at = xml.find("</parameter>", at + 1)) {
    ++closed;
  }
  EXPECT_EQ(closed, params.size()) << "every <parameter> is closed";
  f0r_plugin_info_t info{};
  p.info(&info);
  ASSERT_EQ(static_cast<int>(params.size()), info.num_params);
  f0r_instance_t inst = p.construct(64, 48);
  ASSERT_NE(inst, nullptr);
  for (int i = 0; i < info.num_params; ++i) {
    f0r_param_info_t pi{};
    p.param_info(&pi, i);
    std::map<std::string, std::string>& a = params[i];
    SCOPED_TRACE(pi.name);
    EXPECT_EQ(a["name"], pi.name);
    if (pi.type == F0R_PARAM_DOUBLE) {
      ASSERT_EQ(a["type"], "constant");
      const double factor = a.count("factor") ? std::stod(a["factor"]) : 1;
      const double offset = a.count("offset") ? std::stod(a["offset"]) : 0;
      double x = -1;
      p.get(inst, &x, i);
      EXPECT_NEAR((std::stod(a["default"]) - offset) / factor, x, 1e-9) << "default";
      EXPECT_GE((std::stod(a["min"]) - offset) / factor, 0.0);
      EXPECT_LE((std::stod(a["max"]) - offset) / factor, 1.0);
      EXPECT_LT(std::stod(a["min"]), std::stod(a["max"]));
    } else if (pi.type == F0R_PARAM_BOOL) {
      ASSERT_EQ(a["type"], "bool");
      double x = -1;
      p.get(inst, &x, i);
      EXPECT_EQ(std::stod(a["default"]), x) << "default";
    } else if (pi.type == F0R_PARAM_STRING) {
      ASSERT_TRUE(a["type"] == "keywords" || a["type"] == "list") << a["type"];
      f0r_param_string v = nullptr;
      p.get(inst, &v, i);
      ASSERT_NE(v, nullptr);
      EXPECT_EQ(a["default"], v) << "default";
      if (a["type"] == "list") {
        ASSERT_EQ(a["name"], "output") << "a list whose entries this test does not check";
        for (const std::string& entry :
             std::vector<std::string>(absl::StrSplit(a["paramlist"], ';'))) {
          EXPECT_TRUE(frei0r_plugin::ParseMatteStyle(entry).ok()) << entry;
        }
      }
    } else {
      ADD_FAILURE() << "a parameter type the editors' files do not describe: " << pi.type;
    }
  }
  p.destruct(inst);
  const std::string qml = testing::ReadFileBytes(editors + "/shotcut/sm4depth/meta.qml");
  EXPECT_NE(qml.find(absl::StrCat("mlt_service: \"frei0r.", info.name, "\"")), std::string::npos)
      << qml;
}

// Offline `sm4depth infer` of the frame, through the same mapping. (Not the client library in
// this process: the plugin carries its own copy, and two copies of the generated protobuf code
// in one process abort.)
cv::Mat ExpectedGrey(const cv::Mat& rgba, double hfov_deg) {
  const std::string dir = testing::MakeTempDir("frei0r-expected");
  cv::Mat bgr;
  cv::cvtColor(rgba, bgr, cv::COLOR_RGBA2BGR);
  EXPECT_TRUE(cv::imwrite(dir + "/f.png", bgr));
  const double fx = rgba.cols / 2.0 / std::tan(hfov_deg * M_PI / 360.0);
  std::string out;
  EXPECT_EQ(testing::RunCommand(testing::BinaryDir() +
                                    "/sm4depth infer --random-weights tiny:11 --image " + dir +
                                    "/f.png --fx " + std::to_string(fx) + " --fy " +
                                    std::to_string(fx) + " --out " + dir + "/d.exr",
                                &out),
            0)
      << out;
  auto depth = ReadDepthFile(dir + "/d.exr");
  EXPECT_TRUE(depth.ok());
  cv::Mat matte(rgba.size(), CV_8UC4);
  if (depth.ok()) frei0r_plugin::RenderMatte(*depth, rgba, MatteStyle::kGrey, 0.5, 80, &matte);
  return matte;
}

TEST(Frei0rPlugin, TwoInstancesOnTwoThreadsGiveTheLibrarysDepthMatte) {
  Plugin& p = ThePlugin();
  ASSERT_NE(p.handle, nullptr);
  const cv::Mat frame = TestFrameRgba(320, 240);
  const cv::Mat expected = ExpectedGrey(frame, 60);
  std::vector<cv::Mat> outs(2);
  std::vector<std::thread> threads;
  for (int k = 0; k < 2; ++k) {
    threads.emplace_back([&, k] {
      f0r_instance_t inst = p.construct(320, 240);
      p.SetString(inst, 1, "random:tiny:11");
      for (int i = 0; i < 3; ++i) {
        outs[k] = cv::Mat(240, 320, CV_8UC4, cv::Scalar(1, 2, 3, 4));
        p.update(inst, i / 25.0, frame.ptr<uint32_t>(), outs[k].ptr<uint32_t>());
      }
      p.destruct(inst);
    });
  }
  for (auto& t : threads) t.join();
  cv::Mat same;
  cv::absdiff(outs[0], outs[1], same);
  EXPECT_EQ(cv::countNonZero(same.reshape(1)), 0) << "the two instances agree";
  cv::Mat diff;
  cv::absdiff(outs[0], expected, diff);
  double max_level = 0;
  cv::minMaxLoc(diff.reshape(1), nullptr, &max_level);
  EXPECT_LE(max_level, 1) << "the plugin's matte is offline infer's depth, mapped";
  EXPECT_LE(cv::mean(diff.reshape(1))[0], 0.01);
  std::vector<cv::Mat> channels;
  cv::split(expected, channels);
  EXPECT_GT(cv::countNonZero(channels[3]), 240 * 320 / 4) << "depth where the camera sees";
  EXPECT_LT(cv::countNonZero(channels[3]), 240 * 320) << "transparent outside the field of view";
}

// Captures what the plugin writes to stderr while fn runs.
std::string CaptureStderr(const std::function<void()>& fn) {
  const std::string path = testing::MakeTempDir("stderr") + "/err.txt";
  fflush(stderr);
  const int saved = ::dup(2);
  FILE* f = std::fopen(path.c_str(), "w");
  ::dup2(::fileno(f), 2);
  fn();
  fflush(stderr);
  std::cerr.flush();
  ::dup2(saved, 2);
  ::close(saved);
  std::fclose(f);
  return testing::ReadFileBytes(path);
}

int Count(const std::string& text, const std::string& what) {
  int n = 0;
  for (size_t at = text.find(what); at != std::string::npos; at = text.find(what, at + 1)) ++n;
  return n;
}

TEST(Frei0rPlugin, NoServerGivesTransparentBlackFramesQuicklyAndOneLinePerBurst) {
  Plugin& p = ThePlugin();
  ASSERT_NE(p.handle, nullptr);
  ::setenv("SM4DEPTH_FREI0R_CONNECT_TIMEOUT_MS", "500", 1);
  const cv::Mat frame = TestFrameRgba(160, 120);
  f0r_instance_t inst = p.construct(160, 120);
  p.SetString(inst, 0, "127.0.0.1:1");
  cv::Mat out(120, 160, CV_8UC4);
  const auto t0 = std::chrono::steady_clock::now();
  const std::string log = CaptureStderr([&] {
    for (int i = 0; i < 3; ++i) {
      out.setTo(cv::Scalar(7, 7, 7, 7));
      p.update(inst, i / 25.0, frame.ptr<uint32_t>(), out.ptr<uint32_t>());
      EXPECT_EQ(cv::countNonZero(out.reshape(1)), 0) << "frame " << i;
    }
    // Back in process: depth again, and a line saying so.
    p.SetString(inst, 0, "");
    p.SetString(inst, 1, "random:tiny:11");
    p.update(inst, 0.2, frame.ptr<uint32_t>(), out.ptr<uint32_t>());
  });
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(30));
  EXPECT_GT(cv::countNonZero(out.reshape(1)), 0);
  EXPECT_EQ(Count(log, "no depth from"), 1) << log;
  EXPECT_NE(log.find("127.0.0.1:1"), std::string::npos) << log;
  EXPECT_EQ(Count(log, "depth again"), 1) << log;
  // A bad parameter is a failure like any other: transparent black and a line.
  p.SetString(inst, 5, "sepia");
  const std::string bad = CaptureStderr(
      [&] { p.update(inst, 0.3, frame.ptr<uint32_t>(), out.ptr<uint32_t>()); });
  EXPECT_EQ(cv::countNonZero(out.reshape(1)), 0);
  EXPECT_NE(bad.find("sepia"), std::string::npos) << bad;
  // So is a deadline that is no number: not silently the default.
  p.SetString(inst, 5, "grey");
  CaptureStderr([&] { p.update(inst, 0.4, frame.ptr<uint32_t>(), out.ptr<uint32_t>()); });
  ASSERT_GT(cv::countNonZero(out.reshape(1)), 0) << "depth again: a new burst may begin";
  ::setenv("SM4DEPTH_FREI0R_TIMEOUT_MS", "2s", 1);
  const std::string deadline = CaptureStderr(
      [&] { p.update(inst, 0.5, frame.ptr<uint32_t>(), out.ptr<uint32_t>()); });
  ::unsetenv("SM4DEPTH_FREI0R_TIMEOUT_MS");
  EXPECT_EQ(cv::countNonZero(out.reshape(1)), 0);
  EXPECT_NE(deadline.find("SM4DEPTH_FREI0R_TIMEOUT_MS must be a whole number of milliseconds "
                          ">= 1, got '2s'"),
            std::string::npos)
      << deadline;
  // An empty output is the default (grey), as empty server and weights are (it was an error).
  p.SetString(inst, 5, "");
  CaptureStderr([&] { p.update(inst, 0.6, frame.ptr<uint32_t>(), out.ptr<uint32_t>()); });
  EXPECT_GT(cv::countNonZero(out.reshape(1)), 0) << "an empty output is grey";
  // "random:" names no variant, and says so (it said "give exactly one of a checkpoint and
  // random weights").
  p.SetString(inst, 1, "random:");
  const std::string no_variant = CaptureStderr(
      [&] { p.update(inst, 0.7, frame.ptr<uint32_t>(), out.ptr<uint32_t>()); });
  EXPECT_NE(no_variant.find("weights random: names no variant"), std::string::npos)
      << no_variant;
  p.destruct(inst);
  ::unsetenv("SM4DEPTH_FREI0R_CONNECT_TIMEOUT_MS");
}

// stabilize: the plugin's mattes are those of `sm4depth video --stabilize` on the same frames
// (the library's stable video depth, tested in video_stabilizer_test and stable_video_test),
// the first frame is the plain network's, and later ones are not.
TEST(Frei0rPlugin, StabilizeGivesTheMattesOfTheVideoCommandsStableDepth) {
  const std::string video = "/usr/share/doc/opencv-doc/examples/data/vtest.avi";
  if (!std::ifstream(video).good()) GTEST_SKIP() << video << " missing (opencv-doc)";
  Plugin& p = ThePlugin();
  ASSERT_NE(p.handle, nullptr);
  const std::string dir = testing::MakeTempDir("frei0r-stable");
  constexpr int kFrames = 6;
  std::vector<cv::Mat> rgba;
  {
    cv::VideoCapture cap(video, cv::CAP_FFMPEG);
    cv::Mat bgr;
    for (int i = 0; i < kFrames && cap.read(bgr); ++i) {
      char name[64];
      std::snprintf(name, sizeof(name), "/f%02d.png", i);
      ASSERT_TRUE(cv::imwrite(dir + name, bgr));
      rgba.emplace_back();
      cv::cvtColor(bgr, rgba.back(), cv::COLOR_BGR2RGBA);
    }
  }
  ASSERT_EQ(rgba.size(), static_cast<size_t>(kFrames));
  const int w = rgba[0].cols, h = rgba[0].rows;
  // Both instances on this thread, one frame each in turn.
  f0r_instance_t plain = p.construct(w, h), stable = p.construct(w, h);
  for (f0r_instance_t inst : {plain, stable}) p.SetString(inst, 1, "random:tiny:11");
  double on = 1.0;
  p.set(stable, &on, 6);
  std::vector<cv::Mat> plain_out, stable_out;
  for (int i = 0; i < kFrames; ++i) {
    plain_out.emplace_back(h, w, CV_8UC4);
    stable_out.emplace_back(h, w, CV_8UC4);
    p.update(plain, i / 10.0, rgba[i].ptr<uint32_t>(), plain_out.back().ptr<uint32_t>());
    p.update(stable, i / 10.0, rgba[i].ptr<uint32_t>(), stable_out.back().ptr<uint32_t>());
  }
  p.destruct(plain);
  p.destruct(stable);
  const double f = w / 2.0 / std::tan(60.0 * M_PI / 360.0);
  std::string out;
  ASSERT_EQ(testing::RunCommand(testing::BinaryDir() + "/sm4depth video " + dir +
                                    "/f%02d.png --random-weights tiny:11 --stabilize --fx " +
                                    std::to_string(f) + " --fy " + std::to_string(f) +
                                    " --out " + dir + "/o --depth-exr",
                                &out),
            0)
      << out;
  auto level_diff = [](const cv::Mat& a, const cv::Mat& b, double* max_level) {
    cv::Mat diff;
    cv::absdiff(a, b, diff);
    cv::minMaxLoc(diff.reshape(1), nullptr, max_level);
    return cv::mean(diff.reshape(1))[0];
  };
  double changed = 0;
  for (int i = 0; i < kFrames; ++i) {
    char name[64];
    std::snprintf(name, sizeof(name), "/o/depth/%06d.exr", i);
    auto depth = ReadDepthFile(dir + name);
    ASSERT_TRUE(depth.ok()) << name << ": " << depth.status();
    cv::Mat expected(h, w, CV_8UC4);
    frei0r_plugin::RenderMatte(*depth, rgba[i], MatteStyle::kGrey, 0.5, 80, &expected);
    double max_level = 0;
    EXPECT_LE(level_diff(stable_out[i], expected, &max_level), 0.01) << "frame " << i;
    EXPECT_LE(max_level, 1) << "frame " << i;
    const double vs_plain = level_diff(stable_out[i], plain_out[i], &max_level);
    if (i == 0) {
      EXPECT_EQ(max_level, 0) << "the first frame is the network's own";
    }
    changed += vs_plain;
  }
  EXPECT_GT(changed, 0.5) << "later frames are stabilised";
  // Turned off again: the plain network's matte, from a fresh session.
  f0r_instance_t again = p.construct(w, h);
  p.SetString(again, 1, "random:tiny:11");
  p.set(again, &on, 6);
  cv::Mat scratch(h, w, CV_8UC4), last(h, w, CV_8UC4);
  p.update(again, 0.0, rgba[0].ptr<uint32_t>(), scratch.ptr<uint32_t>());
  double off = 0.0;
  p.set(again, &off, 6);
  p.update(again, 0.1, rgba[1].ptr<uint32_t>(), last.ptr<uint32_t>());
  p.destruct(again);
  double max_level = 0;
  level_diff(last, plain_out[1], &max_level);
  EXPECT_EQ(max_level, 0);
  // Hosts without a panel (Shotcut's entry): the default is SM4DEPTH_FREI0R_STABILIZE's.
  ::setenv("SM4DEPTH_FREI0R_STABILIZE", "1", 1);
  f0r_instance_t from_env = p.construct(w, h);
  ::unsetenv("SM4DEPTH_FREI0R_STABILIZE");
  double got = 0;
  p.get(from_env, &got, 6);
  EXPECT_EQ(got, 1.0);
  p.SetString(from_env, 1, "random:tiny:11");
  for (int i = 0; i < 2; ++i) {
    p.update(from_env, i / 10.0, rgba[i].ptr<uint32_t>(), last.ptr<uint32_t>());
    level_diff(last, stable_out[i], &max_level);
    EXPECT_EQ(max_level, 0) << "frame " << i;
  }
  p.destruct(from_env);
  ::setenv("SM4DEPTH_FREI0R_STABILIZE", "maybe", 1);
  f0r_instance_t bad = p.construct(w, h);
  ::unsetenv("SM4DEPTH_FREI0R_STABILIZE");
  p.SetString(bad, 1, "random:tiny:11");
  const std::string log = CaptureStderr(
      [&] { p.update(bad, 0.0, rgba[0].ptr<uint32_t>(), last.ptr<uint32_t>()); });
  EXPECT_EQ(cv::countNonZero(last.reshape(1)), 0);
  EXPECT_NE(log.find("SM4DEPTH_FREI0R_STABILIZE must be 1 (stable video depth) or 0, got "
                     "'maybe'"),
            std::string::npos)
      << log;
  p.set(bad, &off, 6);  // the host's value wins
  p.update(bad, 0.1, rgba[1].ptr<uint32_t>(), last.ptr<uint32_t>());
  level_diff(last, plain_out[1], &max_level);
  EXPECT_EQ(max_level, 0);
  p.destruct(bad);
}

}  // namespace
}  // namespace sm4depth
