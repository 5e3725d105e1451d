// `sm4depth video` and `sm4depth image` end to end on opencv-doc's vtest.avi: through a server
// and in process (the same files), offline parity, frame selection, Ctrl-C, and a one-line
// error with its exit code for every kind of bad argument or input.
#include <gtest/gtest.h>

#include <algorithm>
#include <fstream>

#include <dirent.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <regex>
#include <sstream>
#include <thread>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/videoio.hpp>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"
#include "fake_depth_server.h"
#include "server_process.h"
#include "sm4depth/calibration.h"
#include "sm4depth/depth_encoding.h"
#include "sm4depth/depth_model.h"
#include "test_support.h"


namespace sm4depth {
namespace {

using testing::FreeLoopbackPort;
using testing::RunCommand;
using testing::WaitUntilListening;

const std::string kData = "/usr/share/doc/opencv-doc/examples/data";
const std::string kVideo = kData + "/vtest.avi";
constexpr char kWeights[] = "tiny:11";

#define REQUIRE_VTEST()                                                             \
  if (!std::ifstream(kVideo).good()) {                                              \
    GTEST_SKIP() << kVideo << " not found (Debian's opencv-doc): video tests skipped"; \
  }

std::string Cli() { return "env -u SM4DEPTH_CHECKPOINT " + testing::BinaryDir() + "/sm4depth"; }

struct Result {
  int code;
  std::string output;
};
Result RunCli(const std::string& args) {
  Result r;
  r.code = RunCommand(Cli() + " " + args, &r.output);
  return r;
}

std::vector<std::string> List(const std::string& dir) {
  std::vector<std::string> names;
  if (DIR* d = ::opendir(dir.c_str())) {
    while (dirent* e = ::readdir(d)) {
      if (e->d_name[0] != '.') names.push_back(e->d_name);
    }
    ::closedir(d);
  }
  std::sort(names.begin(), names.end());
  return names;
}

// Anything under dir with ".partial" in its name (hidden temporaries included).
int PartialFiles(const std::string& dir) {
  int n = 0;
  for (const std::string& sub : {std::string(""), std::string("/depth")}) {
    if (DIR* d = ::opendir((dir + sub).c_str())) {
      while (dirent* e = ::readdir(d)) n += std::string(e->d_name).find(".partial") != std::string::npos;
      ::closedir(d);
    }
  }
  return n;
}

int CountVideoFrames(const std::string& path) {
  cv::VideoCapture cap(path, cv::CAP_FFMPEG);
  if (!cap.isOpened()) return -1;
  int n = 0;
  cv::Mat f;
  while (cap.read(f)) ++n;
  return n;
}

std::vector<std::vector<std::string>> ReadCsv(const std::string& path) {
  std::vector<std::vector<std::string>> rows;
  std::stringstream ss(testing::ReadFileBytes(path));
  std::string line;
  while (std::getline(ss, line)) {
    std::vector<std::string> cells;
    std::stringstream ls(line);
    std::string cell;
    while (std::getline(ls, cell, ',')) cells.push_back(cell);
    if (!line.empty() && line.back() == ',') cells.push_back("");
    rows.push_back(cells);
  }
  return rows;
}

std::vector<float> Floats(const cv::Mat& m) { return {m.begin<float>(), m.end<float>()}; }

std::string Outputs(const std::string& dir) {
  return " --out " + dir + " --depth-png16 mm --depth-exr --preview " + dir +
         "/preview.mp4 --frames-csv " + dir + "/frames.csv";
}

void ExpectCompleteOutputs(const std::string& dir, int frames) {
  std::vector<std::string> files = List(dir + "/depth");
  ASSERT_EQ(files.size(), static_cast<size_t>(2 * frames)) << dir;
  for (int i = 0; i < frames; ++i) {
    char name[16];
    std::snprintf(name, sizeof(name), "%06d", i);
    EXPECT_EQ(files[2 * i], std::string(name) + ".exr");
    EXPECT_EQ(files[2 * i + 1], std::string(name) + ".png");
  }
  EXPECT_EQ(CountVideoFrames(dir + "/preview.mp4"), frames);
  auto csv = ReadCsv(dir + "/frames.csv");
  ASSERT_EQ(csv.size(), static_cast<size_t>(frames + 1));
  const std::vector<std::string> head = {"frame", "name", "timestamp_s", "status", "p_le_8m",
                                         "p_le_24m", "p_le_48m", "p_le_80m", "median_depth_m"};
  for (size_t k = 0; k < head.size(); ++k) EXPECT_EQ(csv[0][k], head[k]);
  for (int i = 0; i < frames; ++i) {
    EXPECT_EQ(csv[i + 1][0], std::to_string(i)) << "in order";
    EXPECT_EQ(csv[i + 1][3], "ok");
    double sum = 0;
    for (int k = 4; k < 8; ++k) sum += std::stod(csv[i + 1][k]);
    EXPECT_NEAR(sum, 1.0, 1e-4);
    EXPECT_GT(std::stod(csv[i + 1][8]), 0);
  }
  EXPECT_EQ(PartialFiles(dir), 0);
}

TEST(VideoCommand, ThroughAServerAndInProcessWriteTheSameCompleteFilesAsOfflineInfer) {
  REQUIRE_VTEST();
  testing::ServerProcess server({"--random-weights", kWeights}, "video");
  ASSERT_TRUE(server.ok()) << server.log();
  const std::string root = testing::MakeTempDir("video");
  const std::string remote = root + "/remote", local = root + "/local";
  Result r = RunCli("video " + kVideo + " --fx 700 --fy 700 --max-frames 24 --server " +
                 server.address() + Outputs(remote));
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find("wrote 24 frames"), std::string::npos) << r.output;
  ExpectCompleteOutputs(remote, 24);

  // Frames 0 and 23 equal `sm4depth infer` on the same decoded frames.
  cv::VideoCapture cap(kVideo, cv::CAP_FFMPEG);
  cv::Mat frame;
  for (int i = 0; i < 24; ++i) {
    ASSERT_TRUE(cap.read(frame));
    if (i != 0 && i != 23) continue;
    const std::string png = root + "/frame" + std::to_string(i) + ".png";
    ASSERT_TRUE(cv::imwrite(png, frame));
    Result off = RunCli("infer --random-weights " + std::string(kWeights) + " --image " + png +
                     " --fx 700 --fy 700 --out " + png + ".exr");
    ASSERT_EQ(off.code, 0) << off.output;
    auto offline = ReadDepthFile(png + ".exr");
    auto served = ReadDepthFile(remote + "/depth/0000" + (i ? "23" : "00") + ".exr");
    ASSERT_TRUE(offline.ok() && served.ok());
    auto e = testing::CompareRelative(*served, Floats(*offline));
    EXPECT_LE(e.mean, 1e-4) << "frame " << i;
  }

  // The same command in process gives the same files.
  r = RunCli("video " + kVideo + " --fx 700 --fy 700 --max-frames 24 --random-weights " +
          kWeights + Outputs(local));
  ASSERT_EQ(r.code, 0) << r.output;
  ExpectCompleteOutputs(local, 24);
  for (int i = 0; i < 24; ++i) {
    char name[16];
    std::snprintf(name, sizeof(name), "/depth/%06d", i);
    auto a = ReadDepthFile(remote + name + ".exr"), b = ReadDepthFile(local + name + ".exr");
    ASSERT_TRUE(a.ok() && b.ok());
    EXPECT_LE(testing::CompareRelative(*a, Floats(*b)).mean, 1e-5) << i;
    cv::Mat pa = cv::imread(remote + name + ".png", cv::IMREAD_UNCHANGED);
    cv::Mat pb = cv::imread(local + name + ".png", cv::IMREAD_UNCHANGED);
    ASSERT_EQ(pa.type(), CV_16U);
    double diff = cv::norm(pa, pb, cv::NORM_INF);
    EXPECT_LE(diff, 1.0) << "millimetres, frame " << i;
    // Millimetres: the EXR's metres x 1000.
    EXPECT_NEAR(pa.at<uint16_t>(288, 384), std::round(a->at<float>(288, 384) * 1000), 1.0);
  }
  auto ca = ReadCsv(remote + "/frames.csv"), cb = ReadCsv(local + "/frames.csv");
  ASSERT_EQ(ca.size(), cb.size());
  for (size_t i = 1; i < ca.size(); ++i) {
    EXPECT_EQ(ca[i][2], cb[i][2]) << "timestamps";
    for (int k = 4; k < 8; ++k) EXPECT_NEAR(std::stod(ca[i][k]), std::stod(cb[i][k]), 1e-4);
  }
}

TEST(VideoCommand, Bf16ThroughAServerAndInProcessAgreesWithFp32) {
  REQUIRE_VTEST();
  if (!CpuSupportsBf16()) GTEST_SKIP() << "this CPU has neither AVX512-BF16 nor AMX";
  testing::ServerProcess server({"--random-weights", kWeights, "--precision", "bf16"}, "bf16");
  ASSERT_TRUE(server.ok()) << server.log();
  const std::string root = testing::MakeTempDir("video_bf16");
  const std::string args = "video " + kVideo + " --fx 700 --fy 700 --max-frames 4 --out ";
  Result remote = RunCli(args + root + "/remote --depth-exr --server " + server.address());
  ASSERT_EQ(remote.code, 0) << remote.output;
  EXPECT_NE(remote.output.find(", bf16"), std::string::npos) << remote.output;
  Result local = RunCli(args + root + "/local --depth-exr --precision bf16 --random-weights " +
                        kWeights);
  ASSERT_EQ(local.code, 0) << local.output;
  EXPECT_NE(local.output.find(", bf16"), std::string::npos) << local.output;
  Result fp32 = RunCli(args + root + "/fp32 --depth-exr --random-weights " + std::string(kWeights));
  ASSERT_EQ(fp32.code, 0) << fp32.output;
  for (int i = 0; i < 4; ++i) {
    char name[32];
    std::snprintf(name, sizeof(name), "/depth/%06d.exr", i);
    auto a = ReadDepthFile(root + "/remote" + name), b = ReadDepthFile(root + "/local" + name);
    auto ref = ReadDepthFile(root + "/fp32" + name);
    ASSERT_TRUE(a.ok() && b.ok() && ref.ok()) << name;
    // Not 1e-5 as in fp32: the batches the two schedulers form differ, and oneDNN's bf16
    // kernels round differently by batch size (0.1 % seen here).
    EXPECT_LE(testing::CompareRelative(*a, Floats(*b)).mean, 5e-3) << "server vs in process, " << i;
    EXPECT_LE(testing::CompareRelative(*a, Floats(*ref)).mean, 0.01) << "bf16 vs fp32, " << i;
  }
}

TEST(VideoCommand, StartStrideAndMaxFramesNameFilesBySourceFrame) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-select");
  Result r = RunCli("video " + kVideo + " --fx 700 --fy 700 --start 10 --stride 5 --max-frames 3 "
                 "--random-weights tiny --out " + dir + " --depth-exr --mask --pointcloud "
                 "--frames-csv " + dir + "/f.csv");
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(List(dir + "/depth"),
            (std::vector<std::string>{"000010.exr", "000015.exr", "000020.exr"}));
  EXPECT_EQ(List(dir + "/mask").size(), 3u);
  EXPECT_EQ(List(dir + "/pointcloud"),
            (std::vector<std::string>{"000010.ply", "000015.ply", "000020.ply"}));
  auto csv = ReadCsv(dir + "/f.csv");
  ASSERT_EQ(csv.size(), 4u);
  EXPECT_EQ(csv[1][0], "10");
  EXPECT_EQ(csv[3][0], "20");
  EXPECT_NEAR(std::stod(csv[2][2]), 1.5, 1e-6) << "vtest.avi runs at 10 fps";
  // The 10th frame's depth equals offline infer on it (the selection skipped exactly).
  cv::VideoCapture cap(kVideo, cv::CAP_FFMPEG);
  cv::Mat frame;
  for (int i = 0; i <= 10; ++i) ASSERT_TRUE(cap.read(frame));
  ASSERT_TRUE(cv::imwrite(dir + "/f10.png", frame));
  ASSERT_EQ(RunCli("infer --random-weights tiny --image " + dir + "/f10.png --fx 700 --fy 700 "
                "--out " + dir + "/f10.exr").code, 0);
  auto a = ReadDepthFile(dir + "/depth/000010.exr"), b = ReadDepthFile(dir + "/f10.exr");
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_LE(testing::CompareRelative(*a, Floats(*b)).mean, 1e-5);
}

// A video cut off part way (a copy interrupted, a recording that crashed): every frame that
// decodes is processed and written, then one warning line says where it ended; FFmpeg's own
// decoder errors ("[msmpeg4 @ 0x...] Error at MB: ...") are not printed. A whole video gets no
// warning.
TEST(VideoCommand, AVideoCutOffPartWayIsProcessedToItsEndWithOneWarning) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-cut");
  const std::string cut = dir + "/cut.avi";
  ASSERT_EQ(RunCommand("head -c 300000 " + kVideo + " > " + cut, nullptr), 0);
  int decodable = 0;
  {
    cv::VideoCapture cap(cut, cv::CAP_FFMPEG);
    ASSERT_EQ(cap.get(cv::CAP_PROP_FRAME_COUNT), 795) << "the header still announces them all";
    cv::Mat frame;
    while (cap.read(frame)) ++decodable;
  }
  ASSERT_GT(decodable, 3);
  ASSERT_LT(decodable, 100);
  Result r = RunCli("video " + cut + " --fx 700 --fy 700 --random-weights tiny --out " + dir +
                    "/o --frames-csv " + dir + "/o/f.csv");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(ReadCsv(dir + "/o/f.csv").size(), static_cast<size_t>(decodable + 1));
  const std::string warning = "sm4depth: warning: " + cut + " ended after " +
                              std::to_string(decodable) +
                              " of the 795 frames it announces: truncated or damaged from there "
                              "on\n";
  EXPECT_NE(r.output.find(warning), std::string::npos) << r.output;
  EXPECT_EQ(r.output.find(" @ 0x"), std::string::npos) << "FFmpeg's own lines:\n" << r.output;
  // The last progress line is the finished one: all there was, and no ETA.
  const size_t last = r.output.rfind("video: ");
  ASSERT_NE(last, std::string::npos) << r.output;
  const std::string final_line = r.output.substr(last, r.output.find('\n', last) - last);
  EXPECT_TRUE(absl::StartsWith(final_line, "video: " + std::to_string(decodable) + "/795 frames"))
      << final_line;
  EXPECT_EQ(final_line.find("ETA"), std::string::npos) << final_line;
  r = RunCli("video " + kVideo + " --fx 700 --fy 700 --start 790 --random-weights tiny --out " +
             dir + "/whole --frames-csv " + dir + "/whole/f.csv");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(ReadCsv(dir + "/whole/f.csv").size(), 6u);
  EXPECT_EQ(r.output.find("warning"), std::string::npos) << r.output;
}

// Intrinsics whose field-of-view window is over the pixel limit (a long lens on the frames)
// are refused once the backend says its limit, before any frame is sent: every frame was
// read, sent and failed alone ("12 of 12 frames have no depth"). In process the limit is
// --max-frame-pixels, through a server the server's. An absurd window names no limit (it
// named a 1099511627776-pixel one that no flag sets).
TEST(VideoCommand, AWindowOverThePixelLimitIsRefusedBeforeAnyFrameIsSent) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-window");
  const std::string run = " --max-frames 3 --depth-exr --out " + dir + "/o --frames-csv " + dir +
                          "/o/f.csv";
  Result r = RunCli("video " + kVideo + " --fx 20000 --fy 20000 --random-weights tiny" + run);
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("sm4depth: intrinsics fx=20000 fy=20000 give a "), std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find(" field-of-view window, over the 40000000-pixel limit "
                          "(--max-frame-pixels raises it)\n"),
            std::string::npos)
      << r.output;
  EXPECT_EQ(r.output.find("have no depth"), std::string::npos) << r.output;
  EXPECT_FALSE(std::ifstream(dir + "/o/f.csv").good()) << "no frame was sent";
  r = RunCli("video " + kVideo + " --fx 1e9 --fy 1e9 --random-weights tiny" + run);
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("far too large for any frame"), std::string::npos) << r.output;
  EXPECT_EQ(r.output.find("1099511627776"), std::string::npos) << r.output;
  testing::ServerProcess server({"--random-weights", kWeights, "--max-frame-pixels", "1000000"},
                                "small-windows");
  ASSERT_TRUE(server.ok()) << server.log();
  r = RunCli("video " + kVideo + " --fx 2000 --fy 2000 --server " + server.address() + run);
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("-pixel limit of the server (its --max-frame-pixels raises it)\n"),
            std::string::npos)
      << r.output;
  EXPECT_EQ(r.output.find("have no depth"), std::string::npos) << r.output;
  // Within it, the frames run.
  r = RunCli("video " + kVideo + " --fx 700 --fy 700 --server " + server.address() + run);
  EXPECT_EQ(r.code, 0) << r.output;
}

// A frame of a video file that does not decode (damaged MJPEG frames here: their SOF marker
// gone) fails alone, with its CSV row, and the frames after it go on, as FFmpeg and players
// go on: a damaged first frame made the whole video "no frames" (exit 2, nothing written),
// and one in the middle ended the run there with a "truncated" warning. --start and --stride
// count the damaged frames as frames. Damage to the end is the end, as before.
TEST(VideoCommand, AFrameThatDoesNotDecodeFailsAloneAndTheRestGoOn) {
  REQUIRE_VTEST();
  if (RunCommand("command -v ffmpeg", nullptr) != 0) GTEST_SKIP() << "ffmpeg is not installed";
  const std::string dir = testing::MakeTempDir("video-damaged");
  ASSERT_EQ(RunCommand("ffmpeg -nostdin -hide_banner -loglevel error -y -i " + kVideo +
                           " -frames:v 8 -vf scale=160:120 -c:v mjpeg " + dir + "/mj.avi",
                       nullptr),
            0);
  const std::string bytes = testing::ReadFileBytes(dir + "/mj.avi");
  std::vector<size_t> starts;  // each frame's JPEG
  for (size_t at = bytes.find("\xff\xd8\xff"); at != std::string::npos;
       at = bytes.find("\xff\xd8\xff", at + 1)) {
    starts.push_back(at);
  }
  ASSERT_EQ(starts.size(), 8u);
  auto damaged = [&](std::vector<int> frames) {
    std::string b = bytes;
    for (int k : frames) {
      const size_t sof = b.find("\xff\xc0", starts[static_cast<size_t>(k)]);
      EXPECT_NE(sof, std::string::npos);
      b[sof + 1] = '\0';
    }
    return b;
  };
  testing::WriteFileBytes(dir + "/d.avi", damaged({0, 4, 5}));
  const std::string run = " --fx 100 --fy 100 --random-weights tiny --depth-exr --out " + dir;
  Result r = RunCli("video " + dir + "/d.avi" + run + "/o --frames-csv " + dir + "/o/f.csv");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("sm4depth: " + dir + "/d.avi: frame 4 could not be decoded (damaged); "
                          "the frames after it go on\n"),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find("sm4depth: 3 of 8 frames could not be read (first: " + dir +
                          "/d.avi: frame 0 could not be decoded"),
            std::string::npos)
      << r.output;
  EXPECT_EQ(r.output.find("warning"), std::string::npos) << r.output;
  auto csv = ReadCsv(dir + "/o/f.csv");
  ASSERT_EQ(csv.size(), 9u);
  const std::vector<std::string> status = {"invalid_argument", "ok", "ok", "ok",
                                           "invalid_argument", "invalid_argument", "ok", "ok"};
  for (size_t i = 0; i < 8; ++i) {
    EXPECT_EQ(csv[i + 1][0], std::to_string(i));
    EXPECT_EQ(csv[i + 1][3], status[i]) << i;
  }
  EXPECT_EQ(csv[7][2], "0.600000") << "the frames after the damage keep their times";
  EXPECT_EQ(List(dir + "/o/depth"),
            (std::vector<std::string>{"000001.exr", "000002.exr", "000003.exr", "000006.exr",
                                      "000007.exr"}));
  // The good frames' depth is that of the undamaged file's frames.
  ASSERT_EQ(RunCli("video " + dir + "/mj.avi" + run + "/whole").code, 0);
  for (const char* name : {"000003.exr", "000006.exr"}) {
    EXPECT_EQ(testing::ReadFileBytes(dir + "/o/depth/" + name),
              testing::ReadFileBytes(dir + "/whole/depth/" + name))
        << name;
  }
  // --start and --stride pass over damaged frames as frames.
  for (const auto& [flags, rows] : std::vector<std::pair<std::string, std::string>>{
           {"--start 3 --stride 2", "3 ok,5 invalid_argument,7 ok"},
           {"--start 4", "4 invalid_argument,5 invalid_argument,6 ok,7 ok"},
           {"--start 1 --stride 4", "1 ok,5 invalid_argument"}}) {
    r = RunCli("video " + dir + "/d.avi " + flags + run + "/s --frames-csv " + dir + "/s.csv");
    EXPECT_EQ(r.code, 2) << flags << "\n" << r.output;
    std::vector<std::string> got;
    for (const auto& row : ReadCsv(dir + "/s.csv")) {
      if (row[0] != "frame") got.push_back(row[0] + " " + row[3]);
    }
    EXPECT_EQ(absl::StrJoin(got, ","), rows) << flags;
  }
  // Damaged from frame 3 to the end: the file ends there, as a truncated one does.
  testing::WriteFileBytes(dir + "/t.avi", damaged({3, 4, 5, 6, 7}));
  r = RunCli("video " + dir + "/t.avi" + run + "/t");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find("sm4depth: warning: " + dir + "/t.avi ended after 3 of the 8 frames it "
                          "announces: truncated or damaged from there on\n"),
            std::string::npos)
      << r.output;
}

// Whole files whose frame count is no count of their frames are not called truncated: a
// variable-frame-rate Matroska (OpenCV estimates its count from duration x rate: 12 frames
// taken for 16) and an MP4 cut without re-encoding (its edit list shows 25 of 50 samples). A
// Matroska cut in half is, by the duration it states.
TEST(VideoCommand, OnlyAFileShortOfWhatItStatesIsCalledTruncated) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-count");
  const std::string ff = "ffmpeg -nostdin -hide_banner -loglevel error -y -i ";
  ASSERT_EQ(RunCommand(ff + kVideo + " -frames:v 16 -vf \"select='not(between(n,4,7))'\" "
                           "-fps_mode vfr -c:v mpeg4 -q:v 5 " + dir + "/vfr.mkv && " +
                           ff + kVideo + " -t 2 -c:v libx264 -g 100 " + dir + "/whole.mp4 && " +
                           "ffmpeg -nostdin -hide_banner -loglevel error -y -ss 1 -i " + dir +
                           "/whole.mp4 -c copy " + dir + "/cut.mp4 && " +
                           ff + kVideo + " -frames:v 60 -c:v mpeg4 -q:v 5 " + dir + "/long.mkv",
                       nullptr),
            0);
  const std::string bytes = testing::ReadFileBytes(dir + "/long.mkv");
  testing::WriteFileBytes(dir + "/half.mkv", bytes.substr(0, bytes.size() / 2));
  for (const char* name : {"vfr.mkv", "cut.mp4", "long.mkv"}) {
    Result r = RunCli("video " + dir + "/" + name + " --fx 300 --fy 300 --random-weights tiny "
                      "--out " + dir + "/o --depth-exr");
    EXPECT_EQ(r.code, 0) << name << "\n" << r.output;
    EXPECT_NE(r.output.find("wrote "), std::string::npos) << name << "\n" << r.output;
    EXPECT_EQ(r.output.find("warning"), std::string::npos) << name << "\n" << r.output;
  }
  Result r = RunCli("video " + dir + "/half.mkv --fx 300 --fy 300 --random-weights tiny --out " +
                    dir + "/h --depth-exr");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find("sm4depth: warning: " + dir + "/half.mkv ended at "),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find(" of the 6.00 s it announces: truncated or damaged from there on\n"),
            std::string::npos)
      << r.output;
}

// A variable-frame-rate H.264 file with B-frames (as phones record): the last frames the
// decoder gives back at the end have no time from OpenCV, and were placed at index / fps: the
// CSV went 2.1 s, 1.0 s, 1.1 s, and the file, taken to end at 1.2 of its 3.2 s, was called
// truncated. They follow the frame before by the last interval now.
TEST(VideoCommand, AVariableFrameRateVideosTimesNeverGoBack) {
  REQUIRE_VTEST();
  if (RunCommand("command -v ffmpeg", nullptr) != 0) GTEST_SKIP() << "ffmpeg is not installed";
  const std::string dir = testing::MakeTempDir("video-vfr");
  ASSERT_EQ(RunCommand("ffmpeg -nostdin -hide_banner -loglevel error -y -i " + kVideo +
                           " -frames:v 12 -vf \"scale=160:120,setpts='if(lt(N,6),N*0.1,"
                           "0.6+(N-6)*0.5)/TB'\" -fps_mode vfr -c:v libx264 -pix_fmt yuv420p " +
                           dir + "/vfr.mp4",
                       nullptr),
            0);
  Result r = RunCli("video " + dir + "/vfr.mp4 --fx 300 --fy 300 --random-weights tiny --out " +
                    dir + "/o --frames-csv " + dir + "/o/f.csv");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(r.output.find("truncated"), std::string::npos) << r.output;
  auto csv = ReadCsv(dir + "/o/f.csv");
  ASSERT_EQ(csv.size(), 13u);
  const std::vector<std::string> times = {"0.000000", "0.100000", "0.200000", "0.300000",
                                          "0.400000", "0.500000", "0.600000", "1.100000",
                                          "1.600000", "2.100000", "2.600000", "3.100000"};
  for (size_t i = 0; i < times.size(); ++i) EXPECT_EQ(csv[i + 1][2], times[i]) << i;
}

// The first `frames` depth EXRs of two output directories agree (mean relative difference).
void ExpectSameDepth(const std::string& a_dir, const std::string& b_dir, int frames) {
  for (int i = 0; i < frames; ++i) {
    char name[32];
    std::snprintf(name, sizeof(name), "/depth/%06d.exr", i);
    auto a = ReadDepthFile(a_dir + name), b = ReadDepthFile(b_dir + name);
    ASSERT_TRUE(a.ok() && b.ok()) << a_dir << name;
    EXPECT_LE(testing::CompareRelative(*a, Floats(*b)).mean, 1e-5) << a_dir << name;
  }
}

// A network stream (here FFmpeg pushing vtest.avi over TCP, as a camera or encoder would) and
// a video piped to standard input: their frames give the depth the file's frames give, in order; one that cannot be opened is one
// line and exit 1 within the stream timeout, and a URL's password is never shown.
TEST(VideoCommand, ReadsANetworkStreamOrStandardInputAsItReadsTheFile) {
  REQUIRE_VTEST();
  if (RunCommand("command -v ffmpeg", nullptr) != 0) GTEST_SKIP() << "ffmpeg is not installed";
  const std::string dir = testing::MakeTempDir("video-stream");
  const int port = FreeLoopbackPort();
  ASSERT_GT(port, 0);
  const std::string url = "tcp://127.0.0.1:" + std::to_string(port);
  const std::string outputs = " --fx 700 --fy 700 --random-weights tiny --max-frames 6 --depth-exr";
  // sm4depth listens (FFmpeg's tcp ?listen=1); the sender retries until it is there (and stops
  // when it has sent it all, or sm4depth has finished: it closes after its 6 frames).
  std::string out;
  const int rc = RunCommand(
      "(" + Cli() + " video '" + url + "?listen=1'" + outputs + " --out " + dir +
          "/stream --frames-csv " + dir + "/stream/f.csv > " + dir + "/stream.log 2>&1; echo $? > " +
          dir + "/stream.rc) & for i in $(seq 100); do [ -e " + dir + "/stream.rc ] && break; "
          "ffmpeg -nostdin -hide_banner -loglevel error -i " + kVideo + " -t 2 -c copy -f "
          "matroska " + url + " 2>/dev/null && break; sleep 0.1; done; wait",
      &out);
  ASSERT_EQ(rc, 0) << out;
  EXPECT_EQ(testing::ReadFileBytes(dir + "/stream.rc"), "0\n")
      << testing::ReadFileBytes(dir + "/stream.log");
  Result r = RunCli("video " + kVideo + outputs + " --out " + dir + "/file");
  ASSERT_EQ(r.code, 0) << r.output;
  auto csv = ReadCsv(dir + "/stream/f.csv");
  ASSERT_EQ(csv.size(), 7u) << testing::ReadFileBytes(dir + "/stream.log");
  for (int i = 0; i < 6; ++i) {
    EXPECT_EQ(csv[i + 1][0], std::to_string(i)) << "in order";
    EXPECT_EQ(csv[i + 1][3], "ok");
  }
  ExpectSameDepth(dir + "/stream", dir + "/file", 6);
  // "-": a video piped in (ffmpeg ... -f matroska - | sm4depth video - ...), the same frames.
  out.clear();
  ASSERT_EQ(RunCommand("ffmpeg -nostdin -hide_banner -loglevel error -i " + kVideo +
                           " -t 2 -c copy -f matroska - 2>/dev/null | " + Cli() + " video -" +
                           outputs + " --out " + dir + "/piped",
                       &out),
            0)
      << out;
  ExpectSameDepth(dir + "/piped", dir + "/file", 6);
  out.clear();
  EXPECT_EQ(RunCommand("echo 'not a video' | " + Cli() + " video -" + outputs + " --out " + dir +
                           "/text",
                       &out),
            2);
  EXPECT_NE(out.find("sm4depth: cannot open video from standard input: "), std::string::npos)
      << out;
  // An ordinary MP4 (its index at the end) gives no frame from a pipe: said why ("no frames").
  out.clear();
  EXPECT_EQ(RunCommand("ffmpeg -nostdin -hide_banner -loglevel error -y -i " + kVideo +
                           " -frames:v 100 -c:v libx264 " + dir + "/plain.mp4 && cat " + dir +
                           "/plain.mp4 | " + Cli() + " video -" + outputs + " --out " + dir +
                           "/mp4 2>&1",
                       &out),
            2);
  EXPECT_NE(out.find("sm4depth: standard input: no frames (an MP4 or MOV with its index at the "
                     "end cannot be read from a pipe: give a streamable container, -f matroska, "
                     "mpegts or nut, or write the MP4 with -movflags +faststart)\n"),
            std::string::npos)
      << out;
  // Nothing there: refused at once, one line, exit 1 (as for a server that cannot be reached).
  r = RunCli("video 'rtsp://viewer:s3cret@127.0.0.1:" + std::to_string(FreeLoopbackPort()) +
             "/live'" + outputs + " --out " + dir + "/none");
  EXPECT_EQ(r.code, 1) << r.output;
  EXPECT_NE(r.output.find("cannot open stream rtsp://viewer:***@127.0.0.1:"), std::string::npos)
      << r.output;
  EXPECT_EQ(r.output.find("s3cret"), std::string::npos) << r.output;
  EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
  // A password holding '@' (the user information ends at the last one): none of it shows.
  r = RunCli("video 'rtsp://viewer:p@ss@127.0.0.1:" + std::to_string(FreeLoopbackPort()) +
             "/live'" + outputs + " --out " + dir + "/none");
  EXPECT_EQ(r.code, 1) << r.output;
  EXPECT_NE(r.output.find("cannot open stream rtsp://viewer:***@127.0.0.1:"), std::string::npos)
      << r.output;
  EXPECT_EQ(r.output.find("ss@"), std::string::npos) << r.output;
}

// A stream whose sender stops sending but keeps the connection open (a camera that froze, a
// link that dropped) is a stall after --stream-timeout: its frames are written, in order, then
// one line and exit 1. It used to end as if the sender had finished: exit 0, a short output.
TEST(VideoCommand, AStreamThatStallsIsAnErrorAfterItsFramesNotTheEnd) {
  REQUIRE_VTEST();
  if (RunCommand("command -v ffmpeg", nullptr) != 0) GTEST_SKIP() << "ffmpeg is not installed";
  const std::string dir = testing::MakeTempDir("video-stall");
  std::string out;
  // 10 frames, then the sender holds the connection for 8 s without a byte. Motion JPEG: a
  // decoder that holds frames back for later ones (vtest.avi's MPEG-4) cannot give its last
  // ones up before the end of the stream, and a stalled stream never reaches it.
  ASSERT_EQ(RunCommand("ffmpeg -nostdin -hide_banner -loglevel error -i " + kVideo +
                           " -t 1 -c:v mjpeg -q:v 2 " + dir + "/clip.mkv",
                       &out),
            0)
      << out;
  const int port = FreeLoopbackPort();
  ASSERT_GT(port, 0);
  const std::string url = "tcp://127.0.0.1:" + std::to_string(port);
  out.clear();
  const int rc = RunCommand(
      "(" + Cli() + " video '" + url + "?listen=1' --stream-timeout 3 --fx 700 --fy 700 "
          "--random-weights tiny --depth-exr --out " + dir + "/o --frames-csv " + dir +
          "/o/f.csv > " + dir + "/stall.log 2>&1; echo $? > " + dir + "/stall.rc) & " +
          WaitUntilListening(port) + "(cat " + dir + "/clip.mkv; sleep 8) | ffmpeg -nostdin "
          "-hide_banner -loglevel error -f matroska -i - -c copy -f matroska " + url +
          " 2>/dev/null; wait",
      &out);
  ASSERT_EQ(rc, 0) << out;
  const std::string log = testing::ReadFileBytes(dir + "/stall.log");
  EXPECT_EQ(testing::ReadFileBytes(dir + "/stall.rc"), "1\n") << log;
  // Every frame that came through FFmpeg is written (its demuxers may keep the last one until
  // the next arrives or the stream ends, which a stalled stream never does).
  auto csv = ReadCsv(dir + "/o/f.csv");
  ASSERT_GE(csv.size(), 6u) << log;
  ASSERT_LE(csv.size(), 11u) << log;
  const int n = static_cast<int>(csv.size()) - 1;
  for (int i = 0; i < n; ++i) {
    EXPECT_EQ(csv[i + 1][0], std::to_string(i)) << "in order";
    EXPECT_EQ(csv[i + 1][3], "ok");
  }
  EXPECT_NE(log.find(absl::StrCat("wrote ", n, " frames")), std::string::npos) << log;
  EXPECT_NE(log.find(absl::StrCat("sm4depth: ", url, "?listen=1 sent nothing for 3 s after frame ",
                                  n - 1, ": it stalled or the connection dropped "
                                  "(--stream-timeout waits longer)\n")),
            std::string::npos)
      << log;
  // The same frames from the file: the same depth; it ends (exit 0) without a stall.
  const Result r = RunCli("video " + dir + "/clip.mkv --stream-timeout 3 --fx 700 --fy 700 "
                          "--random-weights tiny --depth-exr --out " + dir + "/file");
  EXPECT_EQ(r.code, 0) << r.output;
  ExpectSameDepth(dir + "/o", dir + "/file", n);
  // --stream-timeout is a number of seconds in [0.1, 86400].
  for (const char* bad : {"0", "-1", "abc", "1e9"}) {
    const Result b = RunCli("video " + dir + "/clip.mkv --stream-timeout " + std::string(bad) +
                            " --fx 700 --fy 700 --random-weights tiny --depth-exr --out " + dir +
                            "/bad");
    EXPECT_EQ(b.code, 2) << bad << ": " << b.output;
    EXPECT_NE(b.output.find("--stream-timeout: must be a number in [0.1, 86400], got '" +
                            std::string(bad) + "'"),
              std::string::npos)
        << b.output;
  }
}

// A live source faster than the network, with --skip-to-latest: each frame sent is the newest
// there is, so depth keeps up with the source and ends at its last frame; every source frame is
// either answered or counted as skipped. (Without it each frame waits for all before it.)
TEST(VideoCommand, SkipToLatestKeepsUpWithALiveStreamAndCountsWhatItSkips) {
  REQUIRE_VTEST();
  if (RunCommand("command -v ffmpeg", nullptr) != 0) GTEST_SKIP() << "ffmpeg is not installed";
  const std::string dir = testing::MakeTempDir("video-latest");
  std::string out;
  // 160 frames at 40 frames/s, sent in real time: 4 s, faster than the network here.
  ASSERT_EQ(RunCommand("ffmpeg -nostdin -hide_banner -loglevel error -i " + kVideo +
                           " -frames:v 160 -vf setpts=0.25*PTS -r 40 -c:v mjpeg -q:v 3 " + dir +
                           "/fast.mkv",
                       &out),
            0)
      << out;
  const int port = FreeLoopbackPort();
  ASSERT_GT(port, 0);
  const std::string url = "tcp://127.0.0.1:" + std::to_string(port);
  out.clear();
  // MPEG-TS announces no length: a live stream.
  const int rc = RunCommand(
      "(" + Cli() + " video '" + url + "?listen=1' --skip-to-latest --window 1 --fx 700 "
          "--fy 700 --random-weights tiny --out " + dir + "/o --frames-csv " + dir +
          "/o/f.csv --preview " + dir + "/o/p.mp4 > " + dir + "/latest.log 2>&1; echo $? > " +
          dir + "/latest.rc) & " +
          WaitUntilListening(port) + "ffmpeg -nostdin -hide_banner -loglevel error -re -i " + dir +
          "/fast.mkv -c:v mpeg2video -q:v 3 -f mpegts " + url + "; wait",
      &out);
  ASSERT_EQ(rc, 0) << out;
  const std::string log = testing::ReadFileBytes(dir + "/latest.log");
  ASSERT_EQ(testing::ReadFileBytes(dir + "/latest.rc"), "0\n") << log;
  auto csv = ReadCsv(dir + "/o/f.csv");
  ASSERT_GE(csv.size(), 3u) << log;
  const int n = static_cast<int>(csv.size()) - 1;
  int64_t last = -1;
  for (int i = 1; i <= n; ++i) {
    const int64_t index = std::stoll(csv[i][0]);
    EXPECT_GT(index, last) << "in order";
    EXPECT_EQ(csv[i][3], "ok");
    last = index;
  }
  EXPECT_EQ(last, 159) << "depth ends at the source's last frame\n" << log;
  const std::string skipped = absl::StrCat("skipped ", 160 - n, n == 159 ? " frame" : " frames",
                                           " to keep up with the source");
  EXPECT_NE(log.find(absl::StrCat("wrote ", n, " frames")), std::string::npos) << log;
  EXPECT_NE(log.find(skipped), std::string::npos) << "every frame answered or skipped\n" << log;
  EXPECT_LT(n, 160) << "the network here is slower than 40 frames/s\n" << log;
  // The preview keeps the source's time: each skipped frame shows the last one held. It played
  // the n frames sent at 40 frames/s, 2-3 times too fast.
  const int64_t first = std::stoll(csv[1][0]);
  const int64_t slots = 159 - first + 1;
  EXPECT_EQ(cv::VideoCapture(dir + "/o/p.mp4").get(cv::CAP_PROP_FRAME_COUNT), slots) << log;
  EXPECT_NE(log.find(absl::StrCat("preview ", slots, " frames (", slots - n,
                                  " of them held over skipped ones)")),
            std::string::npos)
      << log;
  // For live sources only, and without --start or --stride: one line, exit 2.
  const std::string flags = " --skip-to-latest --fx 700 --fy 700 --random-weights tiny --out " +
                            dir + "/bad --frames-csv " + dir + "/bad/f.csv";
  Result r = RunCli("video " + dir + "/fast.mkv" + flags);
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("sm4depth: --skip-to-latest is for live sources (a camera, or a stream "
                          "that announces no length); " + dir + "/fast.mkv has all its frames "
                          "waiting: use --stride to skip some\n"),
            std::string::npos)
      << r.output;
  EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << r.output;
  r = RunCli("video " + url + flags + " --stride 2");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("sm4depth: --skip-to-latest sends the newest frame each time: --start "
                          "and --stride do not apply\n"),
            std::string::npos)
      << r.output;
}

// Anamorphic video (non-square pixels) with fx = fy given: warned, with the fx that square
// pixels' field of view needs (its depth came out for another field of view without a word).
TEST(VideoCommand, NonSquarePixelsWithEqualFocalLengthsAreWarnedOf) {
  const std::string dir = testing::MakeTempDir("video-sar");
  ASSERT_EQ(RunCommand("ffmpeg -nostdin -hide_banner -loglevel error -f lavfi -i "
                       "testsrc=size=720x480:rate=10 -t 0.2 -vf setsar=32/27 -c:v libx264 "
                       "-pix_fmt yuv420p " + dir + "/ana.mp4",
                       nullptr),
            0);
  const std::string common =
      " --random-weights tiny --out " + dir + "/o --depth-exr";
  Result r = RunCli("video " + dir + "/ana.mp4 --fx 300 --fy 300" + common);
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find("sm4depth: warning: " + dir + "/ana.mp4 has non-square pixels (sample "
                          "aspect ratio 1.185): --fx/--fy are in its stored pixels, so for fy "
                          "300 the field of view of square pixels needs --fx 253.125"),
            std::string::npos)
      << r.output;
  r = RunCli("video " + dir + "/ana.mp4 --fx 253.125 --fy 300" + common + " --preview " + dir +
             "/o/p.mp4");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(r.output.find("non-square"), std::string::npos) << r.output;
  // The preview in square pixels, as a player shows the source: 1440 * 32/27 = 1706.7 wide,
  // 1707, and 1708 for H.264's even size (each half was 720, and played at 3:2 what the source
  // shows at 16:9).
  cv::VideoCapture preview(dir + "/o/p.mp4");
  ASSERT_TRUE(preview.isOpened());
  EXPECT_EQ(preview.get(cv::CAP_PROP_FRAME_WIDTH), 1708);
  EXPECT_EQ(preview.get(cv::CAP_PROP_FRAME_HEIGHT), 480);
}

// --max-frame-pixels on image and video, as infer has it: 40 MP refused 48-200 MP phone photos
// with no way to raise it. The message names the flag.
// A JPEG as a camera writes one with an EXIF orientation tag (0x0112) of `orientation`: an
// APP1 segment with a one-entry little-endian TIFF directory after the start of the image.
std::string JpegWithOrientation(const cv::Mat& image, int orientation) {
  std::vector<uchar> jpeg;
  EXPECT_TRUE(cv::imencode(".jpg", image, jpeg));
  const std::string tiff = std::string("II*\0\x08\0\0\0", 8) + std::string("\x01\0", 2) +
                           std::string("\x12\x01\x03\0\x01\0\0\0", 8) +
                           std::string(1, static_cast<char>(orientation)) +
                           std::string("\0\0\0", 3) + std::string("\0\0\0\0", 4);
  const std::string payload = std::string("Exif\0\0", 6) + tiff;
  const size_t length = payload.size() + 2;
  const std::string app1 = std::string("\xff\xe1", 2) + static_cast<char>(length >> 8) +
                           static_cast<char>(length & 0xff) + payload;
  std::string bytes(jpeg.begin(), jpeg.end());
  return bytes.substr(0, 2) + app1 + bytes.substr(2);
}

// A photo whose EXIF orientation has viewers turn it (a phone held upright) is warned of: its
// depth is for the stored pixels, and came out turned from the photo the user sees, without a
// word. Orientation 1 (as stored) and a file without EXIF get no warning.
TEST(ImageCommand, AnExifOrientationThatTurnsThePhotoIsWarnedOf) {
  const std::string dir = testing::MakeTempDir("image-exif");
  cv::Mat photo(48, 64, CV_8UC3);
  cv::randu(photo, 0, 255);
  testing::WriteFileBytes(dir + "/upright.jpg", JpegWithOrientation(photo, 6));
  testing::WriteFileBytes(dir + "/upside.jpg", JpegWithOrientation(photo, 3));
  testing::WriteFileBytes(dir + "/plain.jpg", JpegWithOrientation(photo, 1));
  ASSERT_TRUE(cv::imwrite(dir + "/none.jpg", photo));
  Result r = RunCli("image " + dir + "/upright.jpg " + dir + "/upside.jpg " + dir +
                    "/plain.jpg " + dir + "/none.jpg --fx 60 --fy 60 --random-weights tiny "
                    "--out " + dir + "/o --depth-exr");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find("sm4depth: warning: " + dir + "/upright.jpg has an EXIF orientation: "
                          "viewers show it turned a quarter turn from its stored 64x48 pixels; "
                          "its depth is for the pixels as stored (as the authors' loading reads "
                          "them), and so are --fx/--fy (for depth as shown, turn the file itself "
                          "first: exiftran -ai or jhead -autorot)\n"),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find(dir + "/upside.jpg has an EXIF orientation: viewers show it turned "
                          "half a turn or mirrored from its stored 64x48 pixels"),
            std::string::npos)
      << r.output;
  EXPECT_EQ(r.output.find("plain.jpg has"), std::string::npos) << r.output;
  EXPECT_EQ(r.output.find("none.jpg has"), std::string::npos) << r.output;
  // The depth is the stored grid's.
  auto depth = ReadDepthFile(dir + "/o/depth/upright.exr");
  ASSERT_TRUE(depth.ok()) << depth.status();
  EXPECT_EQ(depth->size(), cv::Size(64, 48));
  r = RunCli("infer --image " + dir + "/upright.jpg --fx 60 --fy 60 --random-weights tiny "
             "--out " + dir + "/u.pfm");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find("sm4depth: warning: " + dir + "/upright.jpg has an EXIF orientation"),
            std::string::npos)
      << r.output;
}

// So in video and stereo: a sequence of phone photos taken upright came out turned without a
// word, as `image` once did. Once per sequence (its files come from one camera), at the first
// file that turns; each side of a stereo pair for itself.
TEST(VideoCommand, AnImageSequenceWithAnExifOrientationIsWarnedOfOnce) {
  const std::string dir = testing::MakeTempDir("video-exif");
  cv::Mat photo(48, 64, CV_8UC3);
  cv::randu(photo, 0, 255);
  ASSERT_TRUE(cv::imwrite(dir + "/s0.jpg", photo));
  for (int i : {1, 2}) {
    testing::WriteFileBytes(dir + "/s" + std::to_string(i) + ".jpg", JpegWithOrientation(photo, 6));
  }
  Result r = RunCli("video " + dir + "/s%d.jpg --fx 60 --fy 60 --random-weights tiny --out " +
                    dir + "/o --depth-exr");
  EXPECT_EQ(r.code, 0) << r.output;
  const std::string warning = "sm4depth: warning: " + dir + "/s1.jpg has an EXIF orientation: "
                              "viewers show it turned a quarter turn from its stored 64x48 "
                              "pixels; its depth is for the pixels as stored";
  EXPECT_NE(r.output.find(warning), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("(the sequence's later files are not checked)\n"), std::string::npos)
      << r.output;
  EXPECT_EQ(r.output.find("s2.jpg has"), std::string::npos) << r.output;
  EXPECT_EQ(r.output.find("s0.jpg has"), std::string::npos) << r.output;
  EXPECT_EQ(List(dir + "/o/depth").size(), 3u);
  // A still given to video: its own line, without the sequence's remark.
  r = RunCli("video " + dir + "/s1.jpg --fx 60 --fy 60 --random-weights tiny --out " + dir +
             "/one --depth-exr");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find(warning), std::string::npos) << r.output;
  EXPECT_EQ(r.output.find("later files"), std::string::npos) << r.output;
  // stereo: the right side's sequence is warned of too.
  {
    const cv::Mat k = (cv::Mat_<double>(3, 3) << 60, 0, 32, 0, 60, 24, 0, 0, 1);
    cv::FileStorage fs(dir + "/stereo.yml", cv::FileStorage::WRITE);
    fs << "M1" << k << "D1" << cv::Mat::zeros(1, 5, CV_64F) << "M2" << k << "D2"
       << cv::Mat::zeros(1, 5, CV_64F) << "R" << cv::Mat::eye(3, 3, CV_64F) << "T"
       << (cv::Mat_<double>(3, 1) << -0.1, 0, 0);
  }
  ASSERT_TRUE(cv::imwrite(dir + "/l0.jpg", photo));
  ASSERT_TRUE(cv::imwrite(dir + "/l1.jpg", photo));
  r = RunCli("stereo --left " + dir + "/l%d.jpg --right " + dir + "/s%d.jpg --calib " + dir +
             "/stereo.yml --random-weights tiny --out " + dir + "/st --depth-exr");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find(warning), std::string::npos) << r.output;
  EXPECT_EQ(List(dir + "/st/depth").size(), 2u) << r.output;
}

TEST(ImageCommand, MaxFramePixelsIsTheStillsLimitAndItsMessageNamesIt) {
  const std::string dir = testing::MakeTempDir("image-limit");
  ASSERT_TRUE(cv::imwrite(dir + "/a.png", cv::Mat(120, 160, CV_8UC3, cv::Scalar(30, 90, 150))));
  const std::string common = " --fx 150 --fy 150 --random-weights tiny --depth-exr --out " + dir;
  for (const std::string& command : {"image " + dir + "/a.png", "video " + dir + "/a.png"}) {
    Result r = RunCli(command + common + "/small --max-frame-pixels 10000");
    EXPECT_EQ(r.code, 2) << r.output;
    EXPECT_NE(r.output.find("over the 10000-pixel limit (--max-frame-pixels raises it)"),
              std::string::npos)
        << command << "\n" << r.output;
    r = RunCli(command + common + "/large --max-frame-pixels 20000");
    EXPECT_EQ(r.code, 0) << command << "\n" << r.output;
  }
  EXPECT_EQ(List(dir + "/large/depth"), (std::vector<std::string>{"000000.exr", "a.exr"}));
}

// A sequence's file that cannot be read fails alone, with its CSV row in its place, and the
// files after it go on (it stopped the run there); also when it is the first. Exit 2 at the
// end, saying how many.
TEST(VideoCommand, AnImageSequencesUnreadableFileFailsAlone) {
  const std::string dir = testing::MakeTempDir("video-seq-bad");
  for (int i : {0, 1, 2, 3}) {
    cv::Mat frame(72, 96, CV_8UC3, cv::Scalar(20 * i, 90, 150));
    ASSERT_TRUE(cv::imwrite(dir + "/s" + std::to_string(i) + ".png", frame));
  }
  for (int i : {0, 2}) {
    testing::WriteFileBytes(dir + "/s" + std::to_string(i) + ".png", "\x89PNG\r\n\x1a\n cut");
  }
  Result r = RunCli("video " + dir + "/s%d.png --fx 90 --fy 90 --random-weights tiny --out " +
                    dir + "/o --depth-exr --frames-csv " + dir + "/o/f.csv");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("sm4depth: 2 of 4 frames could not be read (first: " + dir +
                          "/s0.png: "),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find("\nsm4depth: " + dir + "/s2.png: "), std::string::npos) << r.output;
  EXPECT_EQ(List(dir + "/o/depth"), (std::vector<std::string>{"000001.exr", "000003.exr"}));
  auto csv = ReadCsv(dir + "/o/f.csv");
  ASSERT_EQ(csv.size(), 5u);
  const std::vector<std::string> names = {"000000", "000001", "000002", "000003"};
  const std::vector<std::string> statuses = {"invalid_argument", "ok", "invalid_argument", "ok"};
  for (size_t i = 0; i < 4; ++i) {
    EXPECT_EQ(csv[i + 1][1], names[i]);
    EXPECT_EQ(csv[i + 1][3], statuses[i]) << names[i];
  }
  EXPECT_NE(csv[3].back().find("s2.png"), std::string::npos) << csv[3].back();
}

// An image sequence is timed as FFmpeg's image2 times it: file n at n / 25 s, or n / --framerate;
// the preview runs at that rate. Every frame had timestamp 0, and the preview ran at 10 fps.
// --framerate for a source with its own timing is refused.
TEST(VideoCommand, AnImageSequenceIsTimedByItsFramerate) {
  const std::string dir = testing::MakeTempDir("video-seq-time");
  for (int i : {0, 1, 2, 3, 4}) {
    cv::Mat frame(72, 96, CV_8UC3, cv::Scalar(20 * i, 90, 150));
    ASSERT_TRUE(cv::imwrite(dir + "/s" + std::to_string(i) + ".png", frame));
  }
  testing::WriteFileBytes(dir + "/s3.png", "\x89PNG\r\n\x1a\n cut");
  Result r = RunCli("video " + dir + "/s%d.png --fx 90 --fy 90 --random-weights tiny --out " +
                    dir + "/o --frames-csv " + dir + "/o/f.csv");
  EXPECT_EQ(r.code, 2) << r.output;  // s3.png
  auto csv = ReadCsv(dir + "/o/f.csv");
  ASSERT_EQ(csv.size(), 6u);
  EXPECT_EQ(csv[0][2], "timestamp_s");
  const std::vector<std::string> at25 = {"0.000000", "0.040000", "0.080000", "0.120000",
                                         "0.160000"};
  for (size_t i = 0; i < 5; ++i) EXPECT_EQ(csv[i + 1][2], at25[i]) << i;
  EXPECT_EQ(csv[4][3], "invalid_argument") << "the unreadable file's row has its time too";
  r = RunCli("video " + dir + "/s%d.png --framerate 10 --stride 2 --fx 90 --fy 90 "
             "--random-weights tiny --out " + dir + "/ten --frames-csv " + dir +
             "/ten/f.csv --preview " + dir + "/ten/p.avi");
  EXPECT_EQ(r.code, 0) << r.output;
  csv = ReadCsv(dir + "/ten/f.csv");
  ASSERT_EQ(csv.size(), 4u);
  EXPECT_EQ(csv[1][2], "0.000000");
  EXPECT_EQ(csv[2][2], "0.200000");
  EXPECT_EQ(csv[3][2], "0.400000");
  cv::VideoCapture preview(dir + "/ten/p.avi");
  ASSERT_TRUE(preview.isOpened());
  EXPECT_NEAR(preview.get(cv::CAP_PROP_FPS), 5.0, 1e-6) << "10 fps, every second frame";
  r = RunCli("video " + kVideo + " --framerate 10 --fx 90 --fy 90 --random-weights tiny --out " +
             dir + "/avi --frames-csv " + dir + "/avi.csv");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("sm4depth: --framerate is for image sequences (a pattern such as "
                          "frames/%06d.png); " + kVideo + " is not one and has its own timing\n"),
            std::string::npos)
      << r.output;
}

// A sequence (or stream) that changes size stops there and says so: the intrinsics hold for the
// first size. It went on with them, and the depth of the later frames was silently wrong.
TEST(VideoCommand, AnImageSequenceThatChangesSizeStopsThereAndSaysSo) {
  const std::string dir = testing::MakeTempDir("video-size");
  for (int i : {0, 1, 2}) {
    cv::Mat frame = i < 2 ? cv::Mat(72, 96, CV_8UC3) : cv::Mat(90, 120, CV_8UC3);
    cv::randu(frame, 0, 255);
    ASSERT_TRUE(cv::imwrite(dir + "/s0" + std::to_string(i) + ".png", frame));
  }
  Result r = RunCli("video " + dir + "/s%02d.png --fx 90 --fy 90 --random-weights tiny --out " +
                    dir + "/o --depth-exr --frames-csv " + dir + "/o/f.csv");
  EXPECT_EQ(r.code, 2) << r.output;
  // The file by its name (it said "s%02d.png: frame 2").
  EXPECT_NE(r.output.find("sm4depth: " + dir + "/s02.png is 120x90, the frames "
                          "before it 96x72: the intrinsics hold for one size (give one size "
                          "per run)\n"),
            std::string::npos)
      << r.output;
  EXPECT_EQ(List(dir + "/o/depth").size(), 2u) << "the frames before it are written";
  EXPECT_EQ(ReadCsv(dir + "/o/f.csv").size(), 3u);
}

// An image sequence stops at the first missing number, as FFmpeg's does; when files follow the
// gap, a warning names the missing one and the next.
TEST(VideoCommand, AnImageSequenceWithAGapStopsThereAndSaysSo) {
  const std::string dir = testing::MakeTempDir("video-gap");
  for (int i : {0, 1, 3}) {
    cv::Mat frame(72, 96, CV_8UC3);
    cv::randu(frame, 0, 255);
    ASSERT_TRUE(cv::imwrite(dir + "/s0" + std::to_string(i) + ".png", frame));
  }
  Result r = RunCli("video " + dir + "/s%02d.png --fx 90 --fy 90 --random-weights tiny --out " +
                    dir + "/o --frames-csv " + dir + "/o/f.csv");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(ReadCsv(dir + "/o/f.csv").size(), 3u) << "a header and frames 0 and 1";
  EXPECT_NE(r.output.find("sm4depth: warning: " + dir + "/s%02d.png stopped at " + dir +
                          "/s02.png, which is missing, but " + dir +
                          "/s03.png and maybe more come after it\n"),
            std::string::npos)
      << r.output;
}

// An image sequence's outputs carry its files' numbers: FFmpeg numbers the frames it extracts
// from 1, and depth/000000.exr was the depth of 0001.png, one off from its image.
TEST(VideoCommand, AnImageSequencesOutputsCarryItsFilesNumbers) {
  const std::string dir = testing::MakeTempDir("video-numbers");
  for (int i : {1, 2}) {
    cv::Mat frame(72, 96, CV_8UC3);
    cv::randu(frame, 0, 255);
    ASSERT_TRUE(cv::imwrite(dir + "/" + std::to_string(i) + ".png", frame));
  }
  Result r = RunCli("video " + dir + "/%d.png --fx 90 --fy 90 --random-weights tiny --out " +
                    dir + "/o --depth-exr --frames-csv " + dir + "/o/f.csv");
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(List(dir + "/o/depth"), (std::vector<std::string>{"000001.exr", "000002.exr"}));
  auto csv = ReadCsv(dir + "/o/f.csv");
  ASSERT_EQ(csv.size(), 3u);
  EXPECT_EQ(csv[1][0], "0") << "the frame column counts frames from 0";
  EXPECT_EQ(csv[1][1], "000001");
  EXPECT_EQ(csv[2][1], "000002");
  // A sequence from 0, and a video, keep their positions.
  ASSERT_TRUE(cv::imwrite(dir + "/0.png", cv::Mat(72, 96, CV_8UC3, cv::Scalar(5, 6, 7))));
  r = RunCli("video " + dir + "/%d.png --fx 90 --fy 90 --random-weights tiny --out " + dir +
             "/zero --depth-exr");
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(List(dir + "/zero/depth"),
            (std::vector<std::string>{"000000.exr", "000001.exr", "000002.exr"}));
}

TEST(VideoCommand, JpegOnTheWireIsAnExplicitOptIn) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-jpeg");
  for (const std::string mode : {"raw", "png", "jpeg"}) {
    const std::string flag = mode == "jpeg" ? " --jpeg-quality 40" : " --transport " + mode;
    Result r = RunCli("video " + kVideo + " --fx 700 --fy 700 --max-frames 1 --random-weights tiny" +
                      flag + " --out " + dir + "/" + mode + " --depth-exr");
    ASSERT_EQ(r.code, 0) << r.output;
  }
  auto raw = ReadDepthFile(dir + "/raw/depth/000000.exr");
  auto png = ReadDepthFile(dir + "/png/depth/000000.exr");
  auto jpeg = ReadDepthFile(dir + "/jpeg/depth/000000.exr");
  ASSERT_TRUE(raw.ok() && png.ok() && jpeg.ok());
  EXPECT_EQ(testing::CompareRelative(*png, Floats(*raw)).max, 0) << "PNG is lossless";
  EXPECT_GT(testing::CompareRelative(*jpeg, Floats(*raw)).mean, 0) << "JPEG changes the pixels";
}

TEST(VideoCommand, CalibrationFileIsScaledToTheFramesAndUndistorts) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-calib");
  // left_intrinsics.yml is for 640x480 frames; vtest.avi is 768x576, the same aspect.
  Result r = RunCli("video " + kVideo + " --calib " + kData + "/left_intrinsics.yml "
                 "--max-frames 2 --random-weights tiny --out " + dir + " --depth-exr");
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find("scaled to the 768x576 frames"), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("undistorting"), std::string::npos) << r.output;
  EXPECT_EQ(List(dir + "/depth").size(), 2u);
}

// A phone's portrait video is stored sideways with a display rotation in its metadata. Its
// frames are turned as FFmpeg (and players) turn them, and a calibration of the camera, made
// for the frames as stored, is turned with them: the depth is that of the same frames stored
// upright (FFmpeg's own turn, losslessly) with the calibration turned to match. Trap: OpenCV
// 4.6 turns such frames the wrong way round (opencv/opencv#22088), so every portrait video
// went to the network upside down; and the stored frames' calibration was refused.
TEST(VideoCommand, ARotatedVideoIsTurnedAsFFmpegTurnsIt) {
  REQUIRE_VTEST();
  if (RunCommand("command -v ffmpeg", nullptr) != 0) GTEST_SKIP() << "ffmpeg is not installed";
  const std::string dir = testing::MakeTempDir("video-rotated");
  const std::string lossless = " -c:v libx264 -qp 0 -pix_fmt yuv444p ";
  std::string out;
  ASSERT_EQ(RunCommand("ffmpeg -nostdin -v error -i " + kVideo + " -frames:v 2" + lossless + dir +
                           "/stored.mp4",
                       &out),
            0)
      << out;
  auto calib = ReadCameraCalibration(kData + "/left_intrinsics.yml");  // 640x480, lens model
  ASSERT_TRUE(calib.ok()) << calib.status();
  cv::VideoCapture stored_cap(dir + "/stored.mp4", cv::CAP_FFMPEG);
  cv::Mat stored;
  ASSERT_TRUE(stored_cap.read(stored));
  for (int tag : {90, 180, 270}) {
    const std::string turned = absl::StrCat(dir, "/turned", tag, ".mp4");
    const std::string upright = absl::StrCat(dir, "/upright", tag, ".mp4");
    ASSERT_EQ(RunCommand("ffmpeg -nostdin -v error -i " + dir + "/stored.mp4 -c copy "
                             "-metadata:s:v:0 rotate=" + std::to_string(tag) + " " + turned +
                             " && ffmpeg -nostdin -v error -i " + turned + lossless + upright,
                         &out),
              0)
        << out;
    // Which way FFmpeg turned it (clockwise degrees), from its pixels.
    cv::VideoCapture upright_cap(upright, cv::CAP_FFMPEG);
    cv::Mat first;
    ASSERT_TRUE(upright_cap.read(first));
    int degrees = -1;
    for (auto [code, d] : {std::pair{cv::ROTATE_90_CLOCKWISE, 90}, std::pair{cv::ROTATE_180, 180},
                           std::pair{cv::ROTATE_90_COUNTERCLOCKWISE, 270}}) {
      cv::Mat t;
      cv::rotate(stored, t, code);
      if (t.size() == first.size() && cv::norm(t, first, cv::NORM_INF) == 0) degrees = d;
    }
    ASSERT_GT(degrees, 0) << "FFmpeg turned " << tag << " losslessly";
    auto turned_calib = calib->Rotated(degrees, cv::Size());
    ASSERT_TRUE(turned_calib.ok()) << turned_calib.status();
    const std::string yml = absl::StrCat(dir, "/upright", tag, ".yml");
    {
      cv::FileStorage fs(yml, cv::FileStorage::WRITE);
      fs << "camera_matrix" << turned_calib->camera_matrix << "distortion_coefficients"
         << turned_calib->distortion << "image_width" << turned_calib->image_size.width
         << "image_height" << turned_calib->image_size.height;
    }
    const std::string common = " --random-weights tiny:11 --depth-exr --out " + dir + "/";
    Result a = RunCli("video " + turned + " --calib " + kData + "/left_intrinsics.yml" + common +
                      "a" + std::to_string(tag));
    ASSERT_EQ(a.code, 0) << a.output;
    EXPECT_NE(a.output.find(absl::StrCat("calibration for 640x480 frames as stored, turned ",
                                         degrees, " degrees with the video's display rotation")),
              std::string::npos)
        << a.output;
    Result b = RunCli("video " + upright + " --calib " + yml + common + "b" +
                      std::to_string(tag));
    ASSERT_EQ(b.code, 0) << b.output;
    // A calibration whose size has only the turned frames' aspect was made on them: as is.
    std::string as_is = "a" + std::to_string(tag);
    if (degrees != 180) {
      as_is = "c" + std::to_string(tag);
      Result c = RunCli("video " + turned + " --calib " + yml + common + as_is);
      ASSERT_EQ(c.code, 0) << c.output;
      EXPECT_EQ(c.output.find("turned"), std::string::npos) << c.output;
    }
    for (const char* frame : {"/depth/000000.exr", "/depth/000001.exr"}) {
      auto da = ReadDepthFile(absl::StrCat(dir, "/a", tag, frame));
      auto db = ReadDepthFile(absl::StrCat(dir, "/b", tag, frame));
      auto dc = ReadDepthFile(absl::StrCat(dir, "/", as_is, frame));
      ASSERT_TRUE(da.ok() && db.ok() && dc.ok()) << tag << frame;
      ASSERT_EQ(da->size(), first.size()) << "depth on the frames as displayed";
      EXPECT_EQ(testing::CompareRelative(*da, Floats(*db)).max, 0) << "rotate=" << tag << frame;
      EXPECT_EQ(testing::CompareRelative(*dc, Floats(*db)).max, 0) << "rotate=" << tag << frame;
    }
  }
  // Stereo rectification is for the views as the cameras deliver them: one line, exit 2.
  Result st = RunCli("stereo --sbs " + dir + "/turned90.mp4 --calib " + kData +
                     "/stereo_calib.xml --random-weights tiny --out " + dir + "/st --depth-exr");
  EXPECT_EQ(st.code, 2) << st.output;
  EXPECT_NE(st.output.find("turned90.mp4 is turned 270 degrees for display (its metadata); stereo "
                           "needs the views as the cameras deliver them"),
            std::string::npos)
      << st.output;
}

// A write that fails part-way (here: a directory where frame 2's depth goes) stops the run with
// that error, and the summary counts only the frames whose outputs were written. It counted
// every frame answered, also the failed one and those after it that were never written.
TEST(VideoCommand, AWriteThatFailsStopsTheRunAndTheSummaryCountsOnlyWhatWasWritten) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-write-fails");
  ASSERT_EQ(::mkdir((dir + "/depth").c_str(), 0755), 0);
  ASSERT_EQ(::mkdir((dir + "/depth/000002.exr").c_str(), 0755), 0);
  Result r = RunCli("video " + kVideo + " --fx 700 --fy 700 --max-frames 12 --random-weights " +
                    kWeights + " --out " + dir + " --depth-exr");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("cannot write " + dir + "/depth/000002.exr"), std::string::npos)
      << r.output;
  const std::vector<std::string> files = List(dir + "/depth");
  const int written = static_cast<int>(
      std::count_if(files.begin(), files.end(), [](const std::string& f) {
        return f != "000002.exr";
      }));
  EXPECT_EQ(written, 2) << "frames 0 and 1";
  EXPECT_NE(r.output.find("wrote 2 frames to " + dir + ": 2 EXR"), std::string::npos)
      << r.output;
}

// A full disk or a file size limit is a failure while running (exit 1, not 2 "bad input"), and
// what it took is not there and not counted. Trap: cv::VideoWriter reports no write error, so a
// preview cut short by the limit (an MP4 without its index, unplayable) was renamed into place
// and the run said "preview 30 frames", exit 0. The limit here is the shell's ulimit -f (the
// same EFBIG a full disk gives as ENOSPC; /dev/full gives that for the CSV).
TEST(VideoCommand, AFullDiskOrSizeLimitIsARuntimeErrorAndLeavesNoTruncatedFile) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-disk-full");
  // (As a user's shell runs it: SIGXFSZ not ignored by the caller; its default killed the run
  // with exit 153 and no line.)
  const std::string limited = "ulimit -f 400; exec " + Cli() + " video " + kVideo +
                              " --fx 700 --fy 700 --random-weights tiny:11 --out " + dir;
  for (const char* ext : {"mp4", "avi"}) {
    const std::string preview = absl::StrCat(dir, "/side.", ext);
    Result r;
    r.code = RunCommand(limited + " --max-frames 30 --preview " + preview, &r.output);
    EXPECT_EQ(r.code, 1) << r.output;
    EXPECT_NE(r.output.find("sm4depth: cannot write the preview " + preview + ": File too large"),
              std::string::npos)
        << r.output;
    EXPECT_NE(r.output.find("wrote 30 frames to " + dir + ": no preview (not written)"),
              std::string::npos)
        << r.output;
    EXPECT_FALSE(std::ifstream(preview).good()) << "no truncated preview under its name";
  }
  // The same preview under no limit is written and checked whole.
  Result fine = RunCli("video " + kVideo + " --fx 700 --fy 700 --max-frames 30 --random-weights "
                       "tiny:11 --out " + dir + " --preview " + dir + "/whole.mp4");
  ASSERT_EQ(fine.code, 0) << fine.output;
  EXPECT_EQ(cv::VideoCapture(dir + "/whole.mp4").get(cv::CAP_PROP_FRAME_COUNT), 30);

  Result exr;
  exr.code = RunCommand(limited + " --max-frames 12 --depth-exr", &exr.output);
  EXPECT_EQ(exr.code, 1) << exr.output;
  EXPECT_NE(exr.output.find(": File too large"), std::string::npos) << exr.output;
  // The frames cancelled after the failed write are not the network's failures: the progress
  // line counted them ("video: 8/12 frames, ..., 4 failed").
  EXPECT_EQ(exr.output.find(" failed"), std::string::npos) << exr.output;

  Result csv = RunCli("video " + kVideo + " --fx 700 --fy 700 --max-frames 3 --random-weights "
                      "tiny:11 --out " + dir + "/c --depth-exr --frames-csv /dev/full");
  EXPECT_EQ(csv.code, 1) << csv.output;
  EXPECT_NE(csv.output.find("3 EXR, no CSV (not written)"), std::string::npos) << csv.output;
  EXPECT_NE(csv.output.find("sm4depth: cannot write /dev/full: No space left on device"),
            std::string::npos)
      << csv.output;
  for (const std::string& f : List(dir)) {
    EXPECT_EQ(f.find(".partial-"), std::string::npos) << "a temporary was left: " << f;
  }
}

TEST(VideoCommand, ProgressIsABarOnATerminalAndPlainLinesOtherwise) {
  REQUIRE_VTEST();
  if (RunCommand("command -v script", nullptr) != 0) GTEST_SKIP() << "no script(1) for a tty";
  const std::string dir = testing::MakeTempDir("video-progress");
  const std::string cmd = testing::BinaryDir() + "/sm4depth video " + kVideo +
                          " --fx 700 --fy 700 --max-frames 8 --random-weights tiny --out " + dir +
                          " --depth-exr";
  std::string tty;
  ASSERT_EQ(RunCommand("script -qec '" + cmd + "' /dev/null", &tty), 0) << tty;
  EXPECT_NE(tty.find("\r\033[K["), std::string::npos) << "redrawn in place: " << tty;
  EXPECT_NE(tty.find("] video: 8/8 frames"), std::string::npos) << tty;
  EXPECT_NE(tty.find(" fps"), std::string::npos);
  std::string plain;
  ASSERT_EQ(RunCommand(cmd + " 2>&1 | cat", &plain), 0) << plain;
  EXPECT_EQ(plain.find('\r'), std::string::npos) << "no carriage returns in logs";
  EXPECT_NE(plain.find("video: 8/8 frames"), std::string::npos) << plain;
}

// On a terminal a still that cannot be read was reported at the end of the bar's line
// ("... 0:00 elapsedsm4depth: b.png: ..."), and the bar stopped short of its total.
TEST(ImageCommand, ABadStillsLineClearsTheBarFirstAndTheBarCountsIt) {
  if (RunCommand("command -v script", nullptr) != 0) GTEST_SKIP() << "no script(1) for a tty";
  const std::string dir = testing::MakeTempDir("image-progress");
  std::string args;
  for (int i = 0; i < 8; ++i) {  // the bar is drawn by the time the bad one is read
    const std::string path = dir + "/" + std::to_string(i) + ".png";
    if (i == 6) {
      testing::WriteFileBytes(path, "junk");
    } else {
      ASSERT_TRUE(cv::imwrite(path, cv::Mat(60, 80, CV_8UC3, cv::Scalar(i, 50, 90))));
    }
    args += " " + path;
  }
  std::string tty;
  EXPECT_EQ(RunCommand("script -qec '" + testing::BinaryDir() + "/sm4depth image" + args +
                           " --fx 80 --fy 80 --window 1 --random-weights tiny --out " + dir +
                           "/o --depth-exr' /dev/null",
                       &tty),
            2)
      << tty;
  const std::string bad = "sm4depth: " + dir + "/6.png: neither JPEG nor PNG";
  const size_t at = tty.find(bad);
  ASSERT_NE(at, std::string::npos) << tty;
  EXPECT_TRUE(at == 0 || tty[at - 1] == '\n' || absl::EndsWith(tty.substr(0, at), "\r\033[K"))
      << "the line starts a line of its own: " << tty;
  EXPECT_NE(tty.find("] image: 8/8 frames, "), std::string::npos) << tty;
  EXPECT_NE(tty.find(", 1 failed, "), std::string::npos) << tty;
}

void InterruptFinishesTheFramesInFlightAndClosesEveryFile(int signal) {
  const std::string dir = testing::MakeTempDir("video-signal-" + std::to_string(signal));
  const std::string log = dir + "/log.txt";
  const std::string binary = testing::BinaryDir() + "/sm4depth";
  std::vector<std::string> args = {binary, "video", kVideo, "--fx", "700", "--fy", "700",
                                   "--max-frames", "500", "--random-weights", kWeights,
                                   "--out", dir, "--depth-png16", "x256", "--preview",
                                   dir + "/preview.mp4", "--frames-csv", dir + "/frames.csv"};
  const pid_t pid = testing::SpawnLogging(args, log);
  ASSERT_GT(pid, 0);
  ASSERT_TRUE(testing::WaitForCondition([&] { return List(dir + "/depth").size() >= 4; },
                                        std::chrono::seconds(120)))
      << testing::ReadFileBytes(log);
  ::kill(pid, signal);
  int status = 0;
  ASSERT_EQ(::waitpid(pid, &status, 0), pid);
  ASSERT_TRUE(WIFEXITED(status)) << "killed by signal " << WTERMSIG(status);
  EXPECT_EQ(WEXITSTATUS(status), 130);
  const std::string text = testing::ReadFileBytes(log);
  std::smatch m;
  ASSERT_TRUE(std::regex_search(text, m, std::regex(R"(interrupted: wrote (\d+) frames)"))) << text;
  const int n = std::stoi(m[1]);
  EXPECT_GE(n, 4);
  EXPECT_LT(n, 500);
  EXPECT_EQ(List(dir + "/depth").size(), static_cast<size_t>(n));
  EXPECT_EQ(CountVideoFrames(dir + "/preview.mp4"), n) << "the preview plays to its last frame";
  EXPECT_EQ(ReadCsv(dir + "/frames.csv").size(), static_cast<size_t>(n + 1));
  EXPECT_EQ(PartialFiles(dir), 0) << "nothing half-written";
  for (const std::string& f : List(dir + "/depth")) {
    cv::Mat png = cv::imread(dir + "/depth/" + f, cv::IMREAD_UNCHANGED);
    EXPECT_EQ(png.type(), CV_16U) << f;
  }
}

TEST(VideoCommand, SigintFinishesTheFramesInFlightAndClosesEveryFile) {
  REQUIRE_VTEST();
  InterruptFinishesTheFramesInFlightAndClosesEveryFile(SIGINT);
}

// A closed terminal or ssh session (SIGHUP) is heard as SIGTERM is: it killed the run, its CSV
// and preview unwritten and their temporary files left behind.
TEST(VideoCommand, SighupFinishesTheFramesInFlightAndClosesEveryFile) {
  REQUIRE_VTEST();
  InterruptFinishesTheFramesInFlightAndClosesEveryFile(SIGHUP);
}

// Ctrl-C is heard while the reader waits for a source that sends nothing: standard input held
// open by its writer (a pipe from a camera or an encoder that paused). The read ran on the
// command's thread inside FFmpeg, and Ctrl-C, even twice, waited for the writer to close.
TEST(VideoCommand, CtrlCIsHeardWhileStandardInputSendsNothing) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-stdin-sigint");
  ASSERT_EQ(RunCommand("ffmpeg -nostdin -hide_banner -loglevel error -i " + kVideo +
                           " -frames:v 12 -c:v mpeg2video -q:v 4 -f matroska " + dir +
                           "/clip.mkv",
                       nullptr),
            0);
  const std::string fifo = dir + "/fifo";
  ASSERT_EQ(::mkfifo(fifo.c_str(), 0600), 0);
  const std::string log = dir + "/log.txt";
  const pid_t pid = testing::SpawnLogging(
      {"/bin/sh", "-c",
       "exec " + testing::BinaryDir() + "/sm4depth video - --fx 500 --fy 500 --random-weights "
       "tiny --out " + dir + "/o --depth-exr --frames-csv " + dir + "/o/f.csv < " + fifo},
      log);
  ASSERT_GT(pid, 0);
  const int writer = ::open(fifo.c_str(), O_WRONLY);  // held open: the pipe does not end
  ASSERT_GE(writer, 0);
  const std::string clip = testing::ReadFileBytes(dir + "/clip.mkv");
  ASSERT_EQ(::write(writer, clip.data(), clip.size()), static_cast<ssize_t>(clip.size()));
  // The frames FFmpeg has whole are done; then it waits for more.
  ASSERT_TRUE(testing::WaitForCondition([&] { return List(dir + "/o/depth").size() >= 8; },
                                        std::chrono::seconds(60)))
      << testing::ReadFileBytes(log);
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  ::kill(pid, SIGINT);
  int status = 0;
  const bool ended = testing::WaitForCondition(
      [&] { return ::waitpid(pid, &status, WNOHANG) == pid; }, std::chrono::seconds(10));
  ::close(writer);
  if (!ended) {
    ::kill(pid, SIGKILL);
    ::waitpid(pid, &status, 0);
  }
  ASSERT_TRUE(ended) << "still waiting for standard input 10 s after Ctrl-C:\n"
                     << testing::ReadFileBytes(log);
  ASSERT_TRUE(WIFEXITED(status)) << "killed by signal " << WTERMSIG(status);
  EXPECT_EQ(WEXITSTATUS(status), 130) << testing::ReadFileBytes(log);
  const size_t written = List(dir + "/o/depth").size();
  EXPECT_EQ(ReadCsv(dir + "/o/f.csv").size(), written + 1) << "every file closed";
  EXPECT_NE(testing::ReadFileBytes(log).find(absl::StrCat("interrupted: wrote ", written)),
            std::string::npos)
      << testing::ReadFileBytes(log);
}

// Standard output carries only the data when it is asked for it (--frames-csv -, infer --json
// -): the summary goes to standard error with the progress. It was the CSV's last row, and it
// made infer's JSON invalid ("Extra data").
TEST(VideoCommand, StandardOutputCarriesOnlyTheDataAskedOf) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-stdout");
  std::string out;
  ASSERT_EQ(RunCommand("(" + Cli() + " video " + kVideo + " --max-frames 2 --fx 500 --fy 500 "
                           "--random-weights tiny --out " + dir + "/o --frames-csv - 2>" + dir +
                           "/err.txt)",
                       &out),
            0)
      << out << testing::ReadFileBytes(dir + "/err.txt");
  std::vector<std::string> lines = absl::StrSplit(absl::StripSuffix(out, "\n"), '\n');
  ASSERT_EQ(lines.size(), 3u) << out;
  EXPECT_TRUE(absl::StartsWith(lines[0], "frame,name,timestamp_s,")) << lines[0];
  for (const std::string& line : lines) {
    EXPECT_EQ(std::count(line.begin(), line.end(), ','),
              std::count(lines[0].begin(), lines[0].end(), ','))
        << line;
  }
  EXPECT_FALSE(std::ifstream("-").good()) << "no file named -";
  EXPECT_NE(testing::ReadFileBytes(dir + "/err.txt").find("wrote 2 frames to"),
            std::string::npos);

  cv::Mat image(60, 80, CV_8UC3, cv::Scalar(40, 80, 120));
  ASSERT_TRUE(cv::imwrite(dir + "/a.png", image));
  for (const char* json : {"-", "/dev/stdout"}) {
    out.clear();
    ASSERT_EQ(RunCommand("(" + Cli() + " infer --image " + dir + "/a.png --fx 60 --fy 60 "
                             "--random-weights tiny --out " + dir + "/a.pfm --json " + json +
                             " 2>/dev/null)",
                         &out),
              0)
        << out;
    EXPECT_TRUE(absl::StartsWith(out, "{")) << out;
    EXPECT_TRUE(absl::EndsWith(absl::StripTrailingAsciiWhitespace(out), "}")) << out;
    EXPECT_EQ(out.find("wrote"), std::string::npos) << out;
  }
}

// A file whose name has a '%' (my%20clip.mp4, as browsers save it) is that file, not a pattern;
// a sequence may start at any number from 0 to 4, as FFmpeg's image2 reads it (from 3 here).
TEST(VideoCommand, APercentInAFilesNameAndSequencesFromTwoToFour) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-percent");
  ASSERT_EQ(RunCommand("cp " + kVideo + " '" + dir + "/my%20clip.avi'", nullptr), 0);
  Result r = RunCli("video '" + dir + "/my%20clip.avi' --max-frames 2 --fx 500 --fy 500 "
                    "--random-weights tiny --out " + dir + "/o --depth-exr");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(List(dir + "/o/depth"), (std::vector<std::string>{"000000.exr", "000001.exr"}));
  for (int i : {3, 4}) {
    cv::Mat frame(72, 96, CV_8UC3, cv::Scalar(10 * i, 90, 150));
    ASSERT_TRUE(cv::imwrite(dir + "/s" + std::to_string(i) + ".png", frame));
  }
  r = RunCli("video " + dir + "/s%d.png --fx 90 --fy 90 --random-weights tiny --out " + dir +
             "/seq --depth-exr");
  EXPECT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(List(dir + "/seq/depth"), (std::vector<std::string>{"000003.exr", "000004.exr"}));
  r = RunCli("video " + dir + "/t%d.png --fx 90 --fy 90 --random-weights tiny --out " + dir +
             "/none --depth-exr");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("no file for any first number from 0 to 4"), std::string::npos)
      << r.output;
}

// `image` through a server lost part-way: every input still has its CSV row, in order (those
// never sent say why), and the run exits 1 saying the server was lost; one Ctrl-C while it is
// gone still exits 130. Trap: of 201 inputs a lost server left about 50 rows (the rest, a bad
// file among them, in neither the CSV nor the summary), and one Ctrl-C in the outage waited for
// the reconnection to give up and exited 1.
TEST(ImageCommand, AServerLostPartWayLeavesARowForEveryInputAndCtrlCIsStill130) {
  const std::string dir = testing::MakeTempDir("image-lost");
  const int kImages = 40;
  ASSERT_EQ(RunCommand("mkdir -p " + dir + "/in", nullptr), 0);
  for (int i = 0; i < kImages; ++i) {
    cv::Mat frame(72, 96, CV_8UC3, cv::Scalar(5 * i, 90, 150));
    ASSERT_TRUE(cv::imwrite(absl::StrFormat("%s/in/f%04d.png", dir, i), frame));
  }
  testing::WriteFileBytes(dir + "/in/f0030.png", "not a png");
  for (const bool interrupt : {false, true}) {
    testing::FakeBehaviour slow;
    slow.network_ms = 100;
    testing::FakeDepthServer server(slow);
    const std::string out = dir + (interrupt ? "/int" : "/lost");
    const std::string log = out + ".log";
    const pid_t pid = testing::SpawnLogging(
        {testing::BinaryDir() + "/sm4depth", "image", dir + "/in", "--fx", "90", "--fy", "90",
         "--server", server.address(), "--connect-timeout", "3", "--window", "2", "--out", out,
         "--depth-exr", "--frames-csv", out + ".csv"},
        log);
    ASSERT_GT(pid, 0);
    ASSERT_TRUE(testing::WaitForCondition([&] { return List(out + "/depth").size() >= 3; },
                                          std::chrono::seconds(60)))
        << testing::ReadFileBytes(log);
    server.Shutdown();
    if (interrupt) {
      std::this_thread::sleep_for(std::chrono::milliseconds(300));
      ::kill(pid, SIGINT);
    }
    int status = 0;
    const bool ended = testing::WaitForCondition(
        [&] { return ::waitpid(pid, &status, WNOHANG) == pid; }, std::chrono::seconds(60));
    if (!ended) {
      ::kill(pid, SIGKILL);
      ::waitpid(pid, &status, 0);
    }
    const std::string said = testing::ReadFileBytes(log);
    ASSERT_TRUE(ended) << said;
    ASSERT_TRUE(WIFEXITED(status)) << said;
    EXPECT_EQ(WEXITSTATUS(status), interrupt ? 130 : 1) << said;
    EXPECT_NE(said.find("sm4depth: lost the server at " + server.address()), std::string::npos)
        << said;
    EXPECT_EQ(said.find("interrupted: wrote") != std::string::npos, interrupt) << said;
    const auto csv = ReadCsv(out + ".csv");
    ASSERT_EQ(csv.size(), 1u + kImages) << testing::ReadFileBytes(out + ".csv");
    int answered = 0, not_sent = 0;
    for (int i = 0; i < kImages; ++i) {
      const auto& row = csv[1 + static_cast<size_t>(i)];
      ASSERT_GE(row.size(), 4u);
      EXPECT_EQ(row[0], std::to_string(i)) << "in input order";
      EXPECT_EQ(row[1], absl::StrFormat("f%04d", i));
      if (row[3] == "ok") ++answered;
      if (row.back().find("not sent: ") == 0) ++not_sent;
    }
    EXPECT_GE(answered, 3);
    EXPECT_GT(not_sent, 0);
    EXPECT_EQ(static_cast<int>(List(out + "/depth").size()), answered);
  }
}

// A second Ctrl-C cancels at once also while the reading thread waits in Send for room in the
// window (the server holds every answer, as a lost or stalled one does): the run ends 130 and
// says how many frames it wrote. The watcher used to start only after the sending loop, so the
// second Ctrl-C went unheard until the server answered.
TEST(VideoCommand, ASecondSigintCancelsWhileTheWindowIsFull) {
  REQUIRE_VTEST();
  testing::FakeBehaviour hold;
  hold.hold = true;
  testing::FakeDepthServer server(hold);
  const std::string dir = testing::MakeTempDir("video-sigint-full");
  const std::string log = dir + "/log.txt";
  const std::string binary = testing::BinaryDir() + "/sm4depth";
  std::vector<std::string> args = {binary, "video", kVideo, "--fx", "700", "--fy", "700",
                                   "--max-frames", "50", "--server", server.address(),
                                   "--window", "2", "--out", dir, "--depth-exr"};
  const pid_t pid = testing::SpawnLogging(args, log);
  ASSERT_GT(pid, 0);
  ASSERT_TRUE(testing::WaitForCondition(
      [&] { return !server.received().empty() && !server.received()[0].empty(); },
      std::chrono::seconds(60)))
      << testing::ReadFileBytes(log);
  std::this_thread::sleep_for(std::chrono::milliseconds(300));  // into Send, waiting for room
  ::kill(pid, SIGINT);
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  ::kill(pid, SIGINT);
  int status = 0;
  const bool ended = testing::WaitForCondition(
      [&] { return ::waitpid(pid, &status, WNOHANG) == pid; }, std::chrono::seconds(15));
  if (!ended) {
    ::kill(pid, SIGKILL);
    ::waitpid(pid, &status, 0);
  }
  server.Release(1000);
  ASSERT_TRUE(ended) << "still waiting 15 s after the second Ctrl-C:\n"
                     << testing::ReadFileBytes(log);
  ASSERT_TRUE(WIFEXITED(status)) << "killed by signal " << WTERMSIG(status);
  EXPECT_EQ(WEXITSTATUS(status), 130) << testing::ReadFileBytes(log);
  EXPECT_NE(testing::ReadFileBytes(log).find("interrupted: wrote 0 frames"), std::string::npos)
      << testing::ReadFileBytes(log);
}

TEST(StreamingCommands, BadArgumentsAndInputsGiveOneLineAndTheirExitCode) {
  REQUIRE_VTEST();
  const std::string dir = testing::MakeTempDir("video-bad");
  testing::WriteFileBytes(dir + "/not_a_video.avi", "hello, this is text");
  testing::WriteFileBytes(dir + "/nomatrix.yml", "%YAML:1.0\nimage_width: 640\n");
  ASSERT_EQ(RunCommand("ffmpeg -v error -f lavfi -i sine=duration=0.2 " + dir + "/sound.wav",
                       nullptr),
            0);
  const std::string out = " --out " + dir + "/o --depth-exr";
  const std::string v = "video " + kVideo;
  struct Case {
    std::string args;
    int code;
    std::string says;
  };
  const std::vector<Case> cases = {
      {v + " --random-weights tiny" + out, 2, "no intrinsics"},
      {"video /nonexistent/clip.mp4 --fx 500 --fy 500 --random-weights tiny" + out, 2,
       "no such file"},
      {"video " + dir + "/not_a_video.avi --fx 500 --fy 500 --random-weights tiny" + out, 2,
       "cannot open video " + dir + "/not_a_video.avi: not a video FFmpeg can read"},
      // (It said "not a video FFmpeg can read" too.)
      {"video " + dir + "/sound.wav --fx 500 --fy 500 --random-weights tiny" + out, 2,
       "cannot open video " + dir + "/sound.wav: it has sound but no video stream"},
      {"video " + dir + " --fx 500 --fy 500 --random-weights tiny" + out, 2,
       "is a directory (for its images give a pattern such as " + dir + "/%06d.png)"},
      {v + " --calib " + dir + "/nomatrix.yml --random-weights tiny" + out, 2, "no camera matrix"},
      {v + " --calib " + dir + "/absent.yml --random-weights tiny" + out, 2, "absent.yml"},
      {v + " --fx 500 --fy 500 --server 127.0.0.1:1 --connect-timeout 1" + out, 1,
       "no sm4depth-server at 127.0.0.1:1"},
      {v + " --fx 500 --fy 500 --random-weights tiny --out " + dir + "/o", 2, "nothing to write"},
      // Where nothing can be written is said before a server is tried (or a network loaded).
      {v + " --fx 500 --fy 500 --server 127.0.0.1:1 --connect-timeout 5 --out /proc/sm4depth "
           "--depth-exr",
       2, "cannot create directory /proc/sm4depth"},
      {v + " --fx 500 --fy 500 --server 127.0.0.1:1 --connect-timeout 5 --out " + dir +
           "/o --frames-csv /proc/sm4depth/f.csv",
       2, "cannot write /proc/sm4depth/f.csv: No such file or directory"},
      // An unset variable (--out "$OUT") wrote depth/ into the root directory.
      {v + " --fx 500 --fy 500 --random-weights tiny --out '' --depth-exr", 2,
       "--out: must not be empty"},
      // An existing directory where no file can be made, found before the network loads (it
      // was at the first frame's depth).
      {v + " --fx 500 --fy 500 --server 127.0.0.1:1 --connect-timeout 5 --out /proc/self "
           "--depth-exr",
       2, "cannot write in /proc/self: "},
      // A principal point whose window misses the frames: refused at once, as infer refuses
      // it (every one of the 795 frames was sent and failed alone).
      {v + " --fx 700 --fy 700 --cx 5000 --cy 10 --server 127.0.0.1:1 --connect-timeout 5" + out,
       2, "puts the field-of-view window outside the 768x576 image"},
      {v + " --fx 500 --fy 500 --random-weights tiny --colorize-range 5:1" + out, 2,
       "--colorize-range"},
      {v + " --fx -5 --fy 500 --random-weights tiny" + out, 2, "focal lengths"},
      {v + " --fx 500 --random-weights tiny" + out, 2, "--fy"},
      {v + " --fx 500 --fy 500 --server 127.0.0.1:1 --random-weights tiny" + out, 2, "excludes"},
      {v + " --fx 500 --fy 500 --server nonsense --connect-timeout 1" + out, 2, "HOST:PORT"},
      // An IPv6 address without brackets was dialled as host ":" on port 1 (exit 1).
      {v + " --fx 500 --fy 500 --server ::1 --connect-timeout 1" + out, 2,
       "server address '::1' is not HOST:PORT (an IPv6 address goes in brackets, its port after "
       "them: [::1]:PORT)"},
      {v + " --fx 500 --fy 500 --random-weights huge07" + out, 2, "huge07"},
      {v + " --fx 500 --fy 500 --start 100000 --random-weights tiny" + out, 2,
       kVideo + ": --start 100000 is past its end (it has 795 frames, numbered from 0)"},
      {"stereo --sbs " + kVideo + " --calib " + kData + "/stereo_calib.xml --start 900 "
           "--random-weights tiny" + out,
       2, kVideo + ": --start 900 is past its end (it has 795 frames, numbered from 0)"},
      {"image /nonexistent.png --fx 5 --fy 5 --random-weights tiny" + out, 2, "cannot read"},
      // A directory given for a file is one line, not an abort (std::ifstream opens it); for
      // image it stands for the images in it, and this one has none.
      {"image " + dir + " --fx 5 --fy 5 --random-weights tiny" + out, 2,
       dir + " is a directory without images in it"},
      {v + " --calib " + dir + " --random-weights tiny" + out, 2,
       "cannot read calibration " + dir + ": Is a directory"},
      {"video 7 --fx 500 --fy 500 --random-weights tiny" + out, 2, "cannot open camera 7"},
      {"stereo --left " + dir + "/x%s.png --right " + dir + "/y%d.png --calib " + kData +
           "/intrinsics.yml --random-weights tiny" + out,
       2, "number field"},
      {"stereo --left " + kData + "/aloeL.jpg --right " + kData +
           "/aloeR.jpg --random-weights tiny" + out,
       2, "no stereo calibration"},
      {"stereo --left " + kData + "/aloeL.jpg --right " + kData + "/aloeR.jpg --calib " + kData +
           "/left_intrinsics.yml --random-weights tiny" + out,
       2, "not a stereo calibration"},
  };
  for (const Case& c : cases) {
    Result r = RunCli(c.args);
    EXPECT_EQ(r.code, c.code) << c.args << "\n" << r.output;
    EXPECT_NE(r.output.find(c.says), std::string::npos) << c.args << "\n" << r.output;
    EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1)
        << "one line: " << c.args << "\n" << r.output;
  }
  // A file whose name starts with '-' is read as a flag: said so (it said "IMG is required").
  testing::WriteFileBytes(dir + "/-dash.png", "any");
  std::string said;
  EXPECT_EQ(RunCommand("cd " + dir + " && " + testing::BinaryDir() + "/sm4depth image -dash.png "
                       "--fx 5 --fy 5 --random-weights tiny --out o --depth-exr 2>&1",
                       &said),
            2);
  EXPECT_EQ(said, "sm4depth: IMG is required; -dash.png was taken for a flag: give it as "
                  "./-dash.png (see sm4depth image --help)\n");
}

// Through a server, a still whose raw pixels are over the message limit (a 24 MP photo) fails
// alone and says how to send it; the images after it are still sent. It stopped them all.
TEST(ImageCommand, AStillTooLargeToSendFailsAloneThroughAServer) {
  testing::FakeDepthServer server;
  const std::string dir = testing::MakeTempDir("image-large");
  cv::Mat small(240, 320, CV_8UC3, cv::Scalar(30, 90, 150));
  ASSERT_TRUE(cv::imwrite(dir + "/a.png", small));
  ASSERT_TRUE(cv::imwrite(dir + "/photo.png", cv::Mat(4000, 6000, CV_8UC3, cv::Scalar(9, 9, 9))));
  ASSERT_TRUE(cv::imwrite(dir + "/c.png", small));
  Result r = RunCli("image " + dir + "/a.png " + dir + "/photo.png " + dir +
                    "/c.png --fx 300 --fy 300 --server " + server.address() + " --out " + dir +
                    "/o --depth-exr --frames-csv " + dir + "/f.csv");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("sm4depth: " + dir + "/photo.png: frame message of "),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find("(send it PNG-encoded with --transport png, or raise "
                          "--max-message-bytes on the server)\n"),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find("1 of 3 images could not be read or sent"), std::string::npos)
      << r.output;
  {
    // Sent as PNG already and still over the limit: no advice to send it as PNG (it was given).
    cv::Mat noise(640, 640, CV_8UC3);
    cv::randu(noise, 0, 255);
    ASSERT_TRUE(cv::imwrite(dir + "/noise.png", noise));
    Result png = RunCli("image " + dir + "/noise.png --fx 300 --fy 300 --server " +
                        server.address() + " --transport png --max-message-bytes 1048576 --out " +
                        dir + "/png --depth-exr");
    EXPECT_EQ(png.code, 2) << png.output;
    EXPECT_NE(png.output.find("-byte message limit (raise --max-message-bytes here and on the "
                              "server)"),
              std::string::npos)
        << png.output;
    EXPECT_EQ(png.output.find("PNG-encoded"), std::string::npos) << png.output;
  }
  EXPECT_EQ(List(dir + "/o/depth"), (std::vector<std::string>{"a.exr", "c.exr"}));
  auto csv = ReadCsv(dir + "/f.csv");
  ASSERT_EQ(csv.size(), 4u);
  EXPECT_EQ(csv[1][1], "a");
  EXPECT_EQ(csv[2][1], "photo");
  EXPECT_EQ(csv[2][3], "resource_exhausted");
  EXPECT_EQ(csv[3][1], "c");
  EXPECT_EQ(csv[3][3], "ok");
}

// A very long wait is a long wait: --connect-timeout 1e10 put the deadline (now + 1e13 ms) past
// the clock's range, in the past, and failed at once against a healthy server.
TEST(StreamingCommands, AVeryLongConnectTimeoutStillConnects) {
  testing::FakeDepthServer server;
  const std::string dir = testing::MakeTempDir("long-timeout");
  ASSERT_TRUE(cv::imwrite(dir + "/a.png", cv::Mat(48, 64, CV_8UC3, cv::Scalar(1, 2, 3))));
  Result r = RunCli("health " + server.address() + " --timeout 1e10");
  EXPECT_EQ(r.code, 0) << r.output;
  r = RunCli("image " + dir + "/a.png --fx 60 --fy 60 --server " + server.address() +
             " --connect-timeout 1e10 --out " + dir + "/o --depth-exr");
  EXPECT_EQ(r.code, 0) << r.output;
}

// A server run with a larger --max-message-bytes sends answers over the default 64 MiB (a 24 MP
// photo's depth on its own grid in FLOAT32: 96 MB) and takes frames over it (the photo as raw
// pixels: 72 MB). The client now takes the server's advertised limit as its own: it refused
// both until --max-message-bytes was given here too. A client limit that is given holds, and
// an answer over it says whose limit it is and how to raise it.
TEST(ImageCommand, TheClientTakesTheServersMessageLimitAndOneGivenHolds) {
  testing::ServerProcess server({"--random-weights", kWeights, "--max-message-bytes",
                                 "268435456"},
                                "big-answers");
  ASSERT_TRUE(server.ok()) << server.log();
  const std::string dir = testing::MakeTempDir("image-big-answer");
  ASSERT_TRUE(cv::imwrite(dir + "/photo.png", cv::Mat(4000, 6000, CV_8UC3, cv::Scalar(9, 9, 9))));
  const std::string cmd = "image " + dir + "/photo.png --fx 3000 --fy 3000 --server " +
                          server.address() + " --depth-exr --out " + dir;
  Result r = RunCli(cmd + "/default");  // raw pixels, FLOAT32 depth: both over 64 MiB
  ASSERT_EQ(r.code, 0) << r.output;
  auto depth = ReadDepthFile(dir + "/default/depth/photo.exr");
  ASSERT_TRUE(depth.ok()) << depth.status();
  EXPECT_EQ(depth->size(), cv::Size(6000, 4000));

  r = RunCli(cmd + "/small --transport png --max-message-bytes 67108864");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("is over this client's message limit"), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("raise this client's --max-message-bytes to the server's (or leave "
                          "it unset: the server's is then used)"),
            std::string::npos)
      << r.output;
  r = RunCli(cmd + "/small-raw --max-message-bytes 67108864");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("bytes is over the 67108864-byte message limit (send it PNG-encoded "
                          "with --transport png, or raise --max-message-bytes here and on the "
                          "server)"),
            std::string::npos)
      << r.output;
  r = RunCli("image " + dir + "/photo.png --fx 3000 --fy 3000 --max-message-bytes 268435456 "
             "--random-weights tiny --out " + dir + "/x --depth-exr");
  EXPECT_EQ(r.code, 2) << "a client flag: " << r.output;
}

// WebP, TIFF, BMP stills were refused by image ("neither JPEG nor PNG") while video read them
// through FFmpeg; now image reads them as video does, the same pixels give the same depth as a
// PNG, and a TIFF sequence runs too. A broken one, or a video, fails alone in one line.
TEST(ImageCommand, OtherFormatsFFmpegReadsGiveThePngsDepth) {
  const std::string dir = testing::MakeTempDir("image-formats");
  cv::Mat img(120, 160, CV_8UC3);
  cv::randu(img, 0, 255);
  ASSERT_TRUE(cv::imwrite(dir + "/a.png", img));
  ASSERT_TRUE(cv::imwrite(dir + "/b.tiff", img));
  ASSERT_TRUE(cv::imwrite(dir + "/c.webp", img, {cv::IMWRITE_WEBP_QUALITY, 101}));
  ASSERT_TRUE(cv::imwrite(dir + "/d.bmp", img));
  Result r = RunCli("image " + dir + "/a.png " + dir + "/b.tiff " + dir + "/c.webp " + dir +
                    "/d.bmp --fx 150 --fy 150 --random-weights tiny --out " + dir +
                    "/o --depth-exr");
  ASSERT_EQ(r.code, 0) << r.output;
  auto png = ReadDepthFile(dir + "/o/depth/a.exr");
  ASSERT_TRUE(png.ok()) << png.status();
  for (const char* name : {"b", "c", "d"}) {
    auto other = ReadDepthFile(dir + "/o/depth/" + name + ".exr");
    ASSERT_TRUE(other.ok()) << name << ": " << other.status();
    EXPECT_EQ(cv::norm(*other, *png, cv::NORM_INF), 0.0) << name;
  }
  // A truncated BMP (OpenCV's own decoder printed a line of its own for it), a video.
  const std::string bmp = testing::ReadFileBytes(dir + "/d.bmp");
  testing::WriteFileBytes(dir + "/cut.bmp", bmp.substr(0, bmp.size() / 3));
  REQUIRE_VTEST();
  // An animated WebP: valid, but not one FFmpeg 5.1 decodes (it was "corrupt or truncated").
  ASSERT_EQ(RunCommand("ffmpeg -nostdin -hide_banner -loglevel error -f lavfi -i "
                       "testsrc=size=64x48:rate=5 -t 0.6 -c:v libwebp_anim -loop 0 " + dir +
                       "/anim.webp",
                       nullptr),
            0);
  // An animated PNG: libpng read its first frame, and it passed for a still.
  ASSERT_EQ(RunCommand("ffmpeg -nostdin -hide_banner -loglevel error -f lavfi -i "
                       "testsrc=size=64x48:rate=5 -t 0.6 -plays 0 -f apng " + dir + "/moving.png",
                       nullptr),
            0);
  r = RunCli("image " + dir + "/cut.bmp " + kVideo + " " + dir + "/anim.webp " + dir +
             "/moving.png " + dir + "/a.png --fx 150 --fy 150 --random-weights tiny --out " + dir +
             "/bad --depth-exr");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("\nsm4depth: " + dir + "/moving.png: an animated PNG, not a still (give "
                          "it to sm4depth video)\n"),
            std::string::npos)
      << r.output;
  // ... which reads all its frames.
  Result v = RunCli("video " + dir + "/moving.png --fx 150 --fy 150 --random-weights tiny --out " +
                    dir + "/apng --depth-exr");
  EXPECT_EQ(v.code, 0) << v.output;
  EXPECT_EQ(List(dir + "/apng/depth").size(), 3u) << v.output;
  EXPECT_NE(r.output.find("\nsm4depth: " + dir + "/anim.webp: an animated WebP, which this "
                          "FFmpeg cannot decode (give its frames as stills: webpmux -get frame N " +
                          dir + "/anim.webp -o frameN.webp, from the webp package)\n"),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find("\nsm4depth: " + dir + "/cut.bmp: neither JPEG nor PNG, and FFmpeg "
                          "cannot decode it (unknown format, corrupt or truncated; first bytes: "
                          "424d"),
            std::string::npos)
      << r.output;
  EXPECT_NE(r.output.find("\nsm4depth: " + kVideo + ": a video or animation, not a still (give "
                          "it to sm4depth video)\n"),
            std::string::npos)
      << r.output;
  // Every line is this program's: none from a decoder.
  std::stringstream lines(r.output);
  for (std::string line; std::getline(lines, line);) {
    EXPECT_TRUE(absl::StartsWith(line, "sm4depth") || absl::StartsWith(line, "image:") ||
                absl::StartsWith(line, "wrote "))
        << line;
  }
  EXPECT_EQ(List(dir + "/bad/depth"), (std::vector<std::string>{"a.exr"}));
  // A still given to video is named once ("cut.jpg: cut.jpg: truncated JPEG" before).
  testing::WriteFileBytes(dir + "/cut.jpg", "\xff\xd8\xff\xe0 not much more");
  r = RunCli("video " + dir + "/cut.jpg --fx 150 --fy 150 --random-weights tiny --out " + dir +
             "/cut --depth-exr");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("sm4depth: " + dir + "/cut.jpg: corrupt"), std::string::npos)
      << r.output;
  EXPECT_EQ(r.output.find(dir + "/cut.jpg: " + dir + "/cut.jpg"), std::string::npos) << r.output;
  ASSERT_TRUE(cv::imwrite(dir + "/s1.tiff", img));
  r = RunCli("video " + dir + "/s%d.tiff --fx 150 --fy 150 --random-weights tiny --out " + dir +
             "/seq --depth-exr");
  ASSERT_EQ(r.code, 0) << r.output;
  auto seq = ReadDepthFile(dir + "/seq/depth/000001.exr");
  ASSERT_TRUE(seq.ok()) << seq.status();
  EXPECT_EQ(cv::norm(*seq, *png, cv::NORM_INF), 0.0);
}

// A directory stands for the images in it, by name; it was refused ("Is a directory").
TEST(ImageCommand, ADirectoryStandsForTheImagesInIt) {
  const std::string dir = testing::MakeTempDir("image-dir");
  ASSERT_EQ(::mkdir((dir + "/photos").c_str(), 0755), 0);
  ASSERT_EQ(::mkdir((dir + "/photos/sub").c_str(), 0755), 0);
  ASSERT_EQ(::mkdir((dir + "/empty").c_str(), 0755), 0);
  const cv::Mat img(60, 80, CV_8UC3, cv::Scalar(10, 120, 200));
  for (const char* name : {"b.JPG", "a.png", "c.tiff", "e.jpe", "sub/d.png", ".hidden.png"}) {
    ASSERT_TRUE(cv::imwrite(dir + "/photos/" + name, img)) << name;
  }
  testing::WriteFileBytes(dir + "/photos/notes.txt", "not an image");
  testing::WriteFileBytes(dir + "/empty/notes.txt", "not an image");
  Result r = RunCli("image " + dir + "/photos/ " + dir + "/sub.png --fx 80 --fy 80 "
                    "--random-weights tiny --out " + dir + "/o --depth-exr --frames-csv " + dir +
                    "/f.csv");
  EXPECT_EQ(r.code, 2) << "sub.png does not exist: " << r.output;
  ASSERT_TRUE(cv::imwrite(dir + "/sub.png", img));
  r = RunCli("image " + dir + "/photos/ " + dir + "/sub.png --fx 80 --fy 80 "
             "--random-weights tiny --out " + dir + "/o --depth-exr --frames-csv " + dir +
             "/f.csv");
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_EQ(List(dir + "/o/depth"),
            (std::vector<std::string>{"a.exr", "b.exr", "c.exr", "e.exr", "sub.exr"}));
  auto csv = ReadCsv(dir + "/f.csv");
  ASSERT_EQ(csv.size(), 6u);
  EXPECT_EQ(csv[1][1], "a");
  EXPECT_EQ(csv[2][1], "b");
  EXPECT_EQ(csv[3][1], "c");
  EXPECT_EQ(csv[4][1], "e");
  EXPECT_EQ(csv[5][1], "sub");
  r = RunCli("image " + dir + "/empty --fx 80 --fy 80 --random-weights tiny --out " + dir +
             "/e --depth-exr");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("sm4depth: " + dir + "/empty is a directory without images in it"),
            std::string::npos)
      << r.output;
}

TEST(ImageCommand, StillsNamedByTheirStemAndABadOneFailsAlone) {
  const std::string dir = testing::MakeTempDir("image");
  cv::Mat a(240, 320, CV_8UC3), b(300, 400, CV_8UC3);
  cv::randu(a, 0, 255);
  cv::randu(b, 0, 255);
  ASSERT_TRUE(cv::imwrite(dir + "/first.png", a));
  ASSERT_TRUE(cv::imwrite(dir + "/second.jpg", b));
  testing::WriteFileBytes(dir + "/broken.png", "\x89PNG\r\n\x1a\n not really");
  Result r = RunCli("image " + dir + "/first.png " + dir + "/broken.png " + dir +
                 "/second.jpg --fx 300 --fy 300 --random-weights tiny --out " + dir +
                 "/o --depth-exr --pointcloud --frames-csv " + dir + "/o/f.csv");
  EXPECT_EQ(r.code, 2) << r.output;
  EXPECT_NE(r.output.find("broken.png"), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("1 of 3 images could not be read"), std::string::npos) << r.output;
  // The bad image is named once in its line (ReadImageFile names it already).
  const std::string named_twice = dir + "/broken.png: " + dir + "/broken.png";
  EXPECT_EQ(r.output.find(named_twice), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("wrote 2 frames to"), std::string::npos) << r.output;
  // The summary's rate counts frames written: failed frames are answered but write nothing.
  // (A window over the network's pixel limit: the backend's to refuse. --fx 1, an empty window,
  // is refused before sending now, as a bad input.)
  Result none = RunCli("image " + dir + "/first.png --fx 20000 --fy 20000 --random-weights tiny "
                       "--out " + dir + "/none --depth-exr");
  EXPECT_EQ(none.code, 2) << none.output;
  EXPECT_NE(none.output.find("1 of 1 frames have no depth"), std::string::npos) << none.output;
  EXPECT_NE(none.output.find("wrote 0 frames"), std::string::npos) << none.output;
  EXPECT_NE(none.output.find(" 0.00 fps"), std::string::npos) << none.output;
  // One that cannot be read and one the network refuses: both are counted, over both inputs.
  // It said "1 of 1 frames have no depth", for two inputs and two failures.
  Result both = RunCli("image " + dir + "/first.png " + dir + "/broken.png --fx 20000 --fy 20000 "
                       "--random-weights tiny --out " + dir + "/both --depth-exr");
  EXPECT_EQ(both.code, 2) << both.output;
  EXPECT_NE(both.output.find("sm4depth: 2 of 2 images have no depth: 1 could not be read or sent "
                             "(first: " + dir + "/broken.png: "),
            std::string::npos)
      << both.output;
  EXPECT_NE(both.output.find("), 1 failed (first: frame 0: "), std::string::npos) << both.output;
  EXPECT_EQ(List(dir + "/o/depth"), (std::vector<std::string>{"first.exr", "second.exr"}));
  EXPECT_EQ(List(dir + "/o/pointcloud").size(), 2u);
  // Every input has its row, in order: the one that could not be read says why. It had none.
  auto csv = ReadCsv(dir + "/o/f.csv");
  ASSERT_EQ(csv.size(), 4u);
  EXPECT_EQ(csv[1][1], "first");
  EXPECT_EQ(csv[2][0], "1");
  EXPECT_EQ(csv[2][1], "broken");
  EXPECT_EQ(csv[2][3], "invalid_argument");
  EXPECT_NE(csv[2].back().find("broken.png: corrupt or truncated PNG"), std::string::npos)
      << csv[2].back();
  EXPECT_EQ(csv[3][1], "second");
  EXPECT_EQ(csv[3][3], "ok");
  EXPECT_NE(r.output.find("CSV 3 rows"), std::string::npos) << r.output;
  ASSERT_EQ(RunCli("infer --random-weights tiny --image " + dir + "/second.jpg --fx 300 --fy 300 "
                "--out " + dir + "/second.exr").code, 0);
  auto x = ReadDepthFile(dir + "/o/depth/second.exr"), y = ReadDepthFile(dir + "/second.exr");
  ASSERT_TRUE(x.ok() && y.ok());
  EXPECT_LE(testing::CompareRelative(*x, Floats(*y)).mean, 1e-5);
}

}  // namespace
}  // namespace sm4depth
