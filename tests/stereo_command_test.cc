// `sm4depth stereo` end to end: the aloe pair with a stereo reference (SGBM), and a side-by-side
// video made here from opencv-doc's chessboard pairs, calibrated here with cv::stereoCalibrate
// and passed as OpenCV stereo_calib's intrinsics.yml + extrinsics.yml.
#include <gtest/gtest.h>

#include <dirent.h>

#include <algorithm>
#include <cmath>
#include <fstream>

#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "absl/strings/match.h"
#include "sm4depth/depth_encoding.h"
#include "test_support.h"

namespace sm4depth {
namespace {

const std::string kData = "/usr/share/doc/opencv-doc/examples/data";

#define REQUIRE_OPENCV_DOC()                                                  \
  if (!std::ifstream(kData + "/aloeL.jpg").good()) {                          \
    GTEST_SKIP() << "opencv-doc is not installed (" << kData << " missing)"; \
  }

int RunCli(const std::string& args, std::string* out) {
  return testing::RunCommand(
      "env -u SM4DEPTH_CHECKPOINT " + testing::BinaryDir() + "/sm4depth " + args, out);
}

std::vector<std::string> Lines(const std::string& path) {
  std::vector<std::string> lines;
  std::stringstream ss(testing::ReadFileBytes(path));
  std::string line;
  while (std::getline(ss, line)) lines.push_back(line);
  return lines;
}

// An OpenCV stereo file for a rectified pair of one camera matrix, no lens distortion, the
// right camera `baseline` along x (in the file's unit).
void WriteRectifiedPair(const std::string& path, const cv::Mat& k, double baseline) {
  cv::FileStorage fs(path, cv::FileStorage::WRITE);
  fs << "M1" << k << "D1" << cv::Mat::zeros(1, 5, CV_64F) << "M2" << k << "D2"
     << cv::Mat::zeros(1, 5, CV_64F) << "R" << cv::Mat::eye(3, 3, CV_64F) << "T"
     << (cv::Mat_<double>(3, 1) << -baseline, 0, 0);
}

// The reference depth is finite wherever it is valid; returns the valid fraction.
double CheckReference(const std::string& path) {
  auto depth = ReadDepthFile(path);
  EXPECT_TRUE(depth.ok()) << path << ": " << depth.status();
  if (!depth.ok()) return 0;
  int valid = 0;
  for (int y = 0; y < depth->rows; ++y) {
    for (int x = 0; x < depth->cols; ++x) {
      const float d = depth->at<float>(y, x);
      EXPECT_TRUE(std::isfinite(d)) << path << " at " << x << "," << y;
      if (!std::isfinite(d)) return 0;
      EXPECT_GE(d, 0.0f);
      valid += d > 0;
    }
  }
  return static_cast<double>(valid) / depth->total();
}

void CheckMetrics(const std::string& dir, size_t frames) {
  auto lines = Lines(dir + "/metrics.csv");
  ASSERT_EQ(lines.size(), frames + 1) << testing::ReadFileBytes(dir + "/metrics.csv");
  EXPECT_EQ(lines[0], "frame,name,delta1,abs_rel,rmse,scale_ratio,valid_fraction");
  for (size_t i = 1; i < lines.size(); ++i) {
    std::stringstream ls(lines[i]);
    std::string cell;
    std::vector<double> v;
    while (std::getline(ls, cell, ',')) v.push_back(std::stod(cell));
    ASSERT_EQ(v.size(), 7u) << lines[i];
    for (double x : v) EXPECT_TRUE(std::isfinite(x)) << lines[i];
    EXPECT_GE(v[2], 0);
    EXPECT_LE(v[2], 1);
    EXPECT_GT(v[6], 0) << "some pixels compared";
  }
  cv::Mat plot = cv::imread(dir + "/rmse.png");
  ASSERT_FALSE(plot.empty());
  EXPECT_EQ(plot.size(), cv::Size(800, 480));
}

// Image sequences' outputs carry the left side's file numbers (from 1 here), as video's do.
TEST(StereoCommand, SequencesAreNamedByTheLeftSidesNumbers) {
  const std::string dir = testing::MakeTempDir("stereo-numbers");
  for (int i : {1, 2}) {
    cv::Mat frame(72, 96, CV_8UC3);
    cv::randu(frame, 0, 255);
    ASSERT_TRUE(cv::imwrite(dir + "/l" + std::to_string(i) + ".png", frame));
    ASSERT_TRUE(cv::imwrite(dir + "/r" + std::to_string(i - 1) + ".png", frame));
  }
  WriteRectifiedPair(dir + "/pair.yml",
                     (cv::Mat_<double>(3, 3) << 90, 0, 48, 0, 90, 36, 0, 0, 1), 0.1);
  std::string out;
  ASSERT_EQ(RunCli("stereo --left " + dir + "/l%d.png --right " + dir + "/r%d.png --calib " +
                       dir + "/pair.yml --random-weights tiny --out " + dir +
                       "/o --depth-exr --reference sgbm --sgbm-disparities 16",
                   &out),
            0)
      << out;
  for (const char* name : {"000001.exr", "000002.exr"}) {
    EXPECT_TRUE(std::ifstream(dir + "/o/depth/" + name).good()) << name << "\n" << out;
    EXPECT_TRUE(std::ifstream(dir + "/o/reference/" + name).good()) << name << "\n" << out;
  }
  // metrics.csv names them too (it had only the position: frame 0 for 000001.exr).
  const std::vector<std::string> rows = Lines(dir + "/o/metrics.csv");
  ASSERT_EQ(rows.size(), 3u);
  EXPECT_TRUE(absl::StartsWith(rows[1], "0,000001,")) << rows[1];
  EXPECT_TRUE(absl::StartsWith(rows[2], "1,000002,")) << rows[2];
}

// A pair with a file of either side that cannot be read fails alone, with its CSV row in its
// place; the pairs after it go on (it stopped the run), also when it is the first. Exit 2 at the
// end, saying how many.
TEST(StereoCommand, APairWithAnUnreadableFileFailsAlone) {
  const std::string dir = testing::MakeTempDir("stereo-bad");
  for (int i : {0, 1, 2, 3}) {
    cv::Mat frame(72, 96, CV_8UC3);
    cv::randu(frame, 0, 255);
    ASSERT_TRUE(cv::imwrite(dir + "/l" + std::to_string(i) + ".png", frame));
    ASSERT_TRUE(cv::imwrite(dir + "/r" + std::to_string(i) + ".png", frame));
  }
  testing::WriteFileBytes(dir + "/l0.png", "\x89PNG\r\n\x1a\n cut");
  testing::WriteFileBytes(dir + "/r2.png", "\x89PNG\r\n\x1a\n cut");
  WriteRectifiedPair(dir + "/pair.yml",
                     (cv::Mat_<double>(3, 3) << 90, 0, 48, 0, 90, 36, 0, 0, 1), 0.1);
  std::string out;
  EXPECT_EQ(RunCli("stereo --left " + dir + "/l%d.png --right " + dir + "/r%d.png --calib " +
                       dir + "/pair.yml --random-weights tiny --out " + dir +
                       "/o --depth-exr --frames-csv " + dir + "/o/f.csv --reference sgbm "
                       "--sgbm-disparities 16",
                   &out),
            2)
      << out;
  EXPECT_TRUE(absl::StrContains(out, "sm4depth: 2 of 4 pairs could not be read (first: " + dir +
                                         "/l0.png: "))
      << out;
  EXPECT_TRUE(absl::StrContains(out, "\nsm4depth: " + dir + "/r2.png: ")) << out;
  for (const char* name : {"000001.exr", "000003.exr"}) {
    EXPECT_TRUE(std::ifstream(dir + "/o/depth/" + name).good()) << name << "\n" << out;
  }
  EXPECT_FALSE(std::ifstream(dir + "/o/depth/000002.exr").good());
  const std::vector<std::string> csv = Lines(dir + "/o/f.csv");
  ASSERT_EQ(csv.size(), 5u);
  EXPECT_TRUE(absl::StartsWith(csv[1], "0,000000,0.000000,invalid_argument,")) << csv[1];
  EXPECT_TRUE(absl::StartsWith(csv[2], "1,000001,0.040000,ok,")) << csv[2];
  EXPECT_TRUE(absl::StartsWith(csv[3], "2,000002,0.080000,invalid_argument,")) << csv[3];
  EXPECT_TRUE(absl::StrContains(csv[3], "r2.png")) << csv[3];
  EXPECT_TRUE(absl::StartsWith(csv[4], "3,000003,0.120000,ok,")) << csv[4];
  EXPECT_EQ(Lines(dir + "/o/metrics.csv").size(), 3u) << "the two pairs with depth";
}

TEST(StereoCommand, AloePairWithAnSgbmReference) {
  REQUIRE_OPENCV_DOC();
  const std::string dir = testing::MakeTempDir("stereo-aloe");
  // Middlebury 2006 full size: rectified already, f = 3740 px, baseline 160 mm.
  WriteRectifiedPair(dir + "/aloe.yml",
                     (cv::Mat_<double>(3, 3) << 3740, 0, 641, 0, 3740, 555, 0, 0, 1), 160);
  std::string out;
  ASSERT_EQ(RunCli("stereo --left " + kData + "/aloeL.jpg --right " + kData +
                    "/aloeR.jpg --calib " + dir + "/aloe.yml --t-unit mm --reference sgbm "
                    "--random-weights tiny --out " + dir + "/o --depth-exr --frames-csv " + dir +
                    "/o/frames.csv --pointcloud",
                &out),
            0)
      << out;
  EXPECT_NE(out.find("metrics.csv 1 rows"), std::string::npos) << out;
  auto depth = ReadDepthFile(dir + "/o/depth/000000.exr");
  ASSERT_TRUE(depth.ok());
  EXPECT_EQ(depth->size(), cv::Size(1282, 1110));
  EXPECT_GT(CheckReference(dir + "/o/reference/000000.exr"), 0.4);
  CheckMetrics(dir + "/o", 1);
  EXPECT_EQ(Lines(dir + "/o/frames.csv").size(), 2u);
}

TEST(StereoCommand, SideBySideVideoWithCalibrationFromTheChessboardPairs) {
  REQUIRE_OPENCV_DOC();
  const std::string dir = testing::MakeTempDir("stereo-sbs");
  // R and T from the chessboard pairs, with the intrinsics of opencv-doc's intrinsics.yml.
  cv::FileStorage in(kData + "/intrinsics.yml", cv::FileStorage::READ);
  cv::Mat m1, d1, m2, d2;
  in["M1"] >> m1;
  in["D1"] >> d1;
  in["M2"] >> m2;
  in["D2"] >> d2;
  const cv::Size board(9, 6);
  const double square_m = 0.025;
  std::vector<std::vector<cv::Point3f>> object;
  std::vector<std::vector<cv::Point2f>> left_points, right_points;
  std::vector<std::pair<cv::Mat, cv::Mat>> pairs;
  for (int i : {1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14}) {
    char l[64], r[64];
    std::snprintf(l, sizeof(l), "/left%02d.jpg", i);
    std::snprintf(r, sizeof(r), "/right%02d.jpg", i);
    cv::Mat left = cv::imread(kData + l, cv::IMREAD_GRAYSCALE);
    cv::Mat right = cv::imread(kData + r, cv::IMREAD_GRAYSCALE);
    ASSERT_FALSE(left.empty() || right.empty());
    std::vector<cv::Point2f> cl, cr;
    if (!cv::findChessboardCorners(left, board, cl) || !cv::findChessboardCorners(right, board, cr)) {
      continue;
    }
    cv::cornerSubPix(left, cl, {11, 11}, {-1, -1}, {cv::TermCriteria::EPS + cv::TermCriteria::COUNT, 30, 0.01});
    cv::cornerSubPix(right, cr, {11, 11}, {-1, -1}, {cv::TermCriteria::EPS + cv::TermCriteria::COUNT, 30, 0.01});
    std::vector<cv::Point3f> obj;
    for (int y = 0; y < board.height; ++y) {
      for (int x = 0; x < board.width; ++x) obj.emplace_back(x * square_m, y * square_m, 0);
    }
    object.push_back(obj);
    left_points.push_back(cl);
    right_points.push_back(cr);
    pairs.emplace_back(left, right);
  }
  ASSERT_GE(pairs.size(), 8u);
  cv::Mat R, T, E, F;
  const double rms = cv::stereoCalibrate(object, left_points, right_points, m1, d1, m2, d2,
                                         cv::Size(640, 480), R, T, E, F,
                                         cv::CALIB_FIX_INTRINSIC);
  EXPECT_LT(rms, 2.0);
  EXPECT_LT(T.at<double>(0), 0) << "the right camera is to the right";
  {
    cv::FileStorage fs(dir + "/extrinsics.yml", cv::FileStorage::WRITE);
    fs << "R" << R << "T" << T;
  }
  // A side-by-side video (left | right) of four pairs.
  const std::string video = dir + "/sbs.avi";
  {
    cv::VideoWriter w(video, cv::CAP_FFMPEG, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 2,
                      cv::Size(1280, 480));
    ASSERT_TRUE(w.isOpened());
    for (size_t i = 0; i < 4; ++i) {
      cv::Mat l, r, sbs;
      cv::cvtColor(pairs[i].first, l, cv::COLOR_GRAY2BGR);
      cv::cvtColor(pairs[i].second, r, cv::COLOR_GRAY2BGR);
      cv::hconcat(l, r, sbs);
      w.write(sbs);
    }
  }
  std::string out;
  ASSERT_EQ(RunCli("stereo --sbs " + video + " --calib " + kData + "/intrinsics.yml --extrinsics " +
                    dir + "/extrinsics.yml --reference sgbm --sgbm-disparities 64 "
                    "--random-weights tiny --out " + dir + "/o --depth-png16 mm --preview " +
                    dir + "/o/preview.mp4 --frames-csv " + dir + "/o/frames.csv",
                &out),
            0)
      << out;
  CheckMetrics(dir + "/o", 4);
  for (int i = 0; i < 4; ++i) {
    char name[64];
    std::snprintf(name, sizeof(name), "/o/reference/%06d.exr", i);
    EXPECT_GT(CheckReference(dir + name), 0.02) << name;
    std::snprintf(name, sizeof(name), "/o/depth/%06d.png", i);
    cv::Mat png = cv::imread(dir + name, cv::IMREAD_UNCHANGED);
    EXPECT_EQ(png.size(), cv::Size(640, 480)) << name;
  }
  cv::VideoCapture preview(dir + "/o/preview.mp4", cv::CAP_FFMPEG);
  int frames = 0;
  cv::Mat f;
  cv::Size size;
  while (preview.read(f)) {
    ++frames;
    size = f.size();
  }
  EXPECT_EQ(frames, 4);
  EXPECT_EQ(size, cv::Size(1280, 480)) << "rectified left | depth";
  // Two files, the right one a pair short: the pairs there are, and one warning that says so
  // (the left's last frame has no partner).
  for (const char* side : {"left", "right"}) {
    cv::VideoWriter w(dir + "/" + side + ".avi", cv::CAP_FFMPEG,
                      cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 2, cv::Size(640, 480));
    ASSERT_TRUE(w.isOpened());
    for (size_t i = 0; i < (side[0] == 'l' ? 4u : 3u); ++i) {
      cv::Mat bgr;
      cv::cvtColor(side[0] == 'l' ? pairs[i].first : pairs[i].second, bgr, cv::COLOR_GRAY2BGR);
      w.write(bgr);
    }
  }
  out.clear();
  ASSERT_EQ(RunCli("stereo --left " + dir + "/left.avi --right " + dir + "/right.avi --calib " +
                       kData + "/intrinsics.yml --extrinsics " + dir + "/extrinsics.yml "
                       "--random-weights tiny --stabilize --out " + dir +
                       "/two --frames-csv " + dir + "/two/frames.csv",
                   &out),
            0)
      << out;
  const std::vector<std::string> rows = Lines(dir + "/two/frames.csv");
  ASSERT_EQ(rows.size(), 4u) << "a header and three pairs";
  // --stabilize: the left view's depth as a stable video stream (the CSV's stabiliser columns).
  auto cells = [](const std::string& row) {
    std::vector<std::string> c;
    std::stringstream ss(row);
    std::string cell;
    while (std::getline(ss, cell, ',')) c.push_back(cell);
    return c;
  };
  const std::vector<std::string> header = cells(rows[0]);
  const size_t used = std::find(header.begin(), header.end(), "used_scale_m") - header.begin();
  const size_t reason = std::find(header.begin(), header.end(), "reset_reason") - header.begin();
  ASSERT_LT(reason, header.size());
  EXPECT_EQ(cells(rows[1])[reason], "first frame") << rows[1];
  for (size_t i = 1; i < rows.size(); ++i) EXPECT_NE(cells(rows[i])[used], "") << rows[i];
  EXPECT_NE(out.find("sm4depth: warning: " + dir + "/right.avi ended after 3 pairs while " +
                     dir + "/left.avi goes on\n"),
            std::string::npos)
      << out;
  // An odd-width side-by-side frame cannot be split.
  ASSERT_TRUE(cv::imwrite(dir + "/odd.png", cv::Mat(480, 1281, CV_8UC3, cv::Scalar(90, 90, 90))));
  std::string bad;
  EXPECT_EQ(RunCli("stereo --sbs " + dir + "/odd.png --calib " + kData + "/intrinsics.yml "
                "--extrinsics " + dir + "/extrinsics.yml --random-weights tiny --out " + dir +
                "/odd --depth-exr",
                &bad),
            2)
      << bad;
  EXPECT_NE(bad.find("even width"), std::string::npos) << bad;
}

// A pair where one side gives no frame names that side (it named the one announcing fewer
// frames, the good file when the empty one announced none); SGBM settings that cannot work are
// refused before anything runs; a frame with nothing to compare has empty metrics, not zeros.
TEST(StereoCommand, AnEmptySideIsNamedAndSgbmSettingsAreCheckedFirst) {
  const std::string dir = testing::MakeTempDir("stereo-checks");
  WriteRectifiedPair(dir + "/calib.yml",
                     (cv::Mat_<double>(3, 3) << 80, 0, 48, 0, 80, 32, 0, 0, 1), 0.1);
  const std::string grey = dir + "/grey.avi", empty = dir + "/empty.avi";
  {
    cv::VideoWriter w(grey, cv::CAP_FFMPEG, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 2,
                      cv::Size(96, 64));
    ASSERT_TRUE(w.isOpened());
    for (int i = 0; i < 2; ++i) w.write(cv::Mat(64, 96, CV_8UC3, cv::Scalar(128, 128, 128)));
    cv::VideoWriter e(empty, cv::CAP_FFMPEG, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 2,
                      cv::Size(96, 64));
    ASSERT_TRUE(e.isOpened());
  }
  const std::string common = " --calib " + dir + "/calib.yml --random-weights tiny --out " + dir;
  for (const std::string& pair : {"--left " + grey + " --right " + empty,
                                  "--left " + empty + " --right " + grey}) {
    std::string out;
    EXPECT_EQ(RunCli("stereo " + pair + common + "/e --depth-exr", &out), 2) << out;
    EXPECT_NE(out.find("sm4depth: " + empty + ": no frames\n"), std::string::npos)
        << pair << "\n" << out;
  }
  std::string out;
  EXPECT_EQ(RunCli("stereo --left " + grey + " --right " + grey + common +
                       "/wide --depth-exr --reference sgbm --sgbm-disparities 96",
                   &out),
            2)
      << out;
  EXPECT_NE(out.find("--sgbm-disparities 96 is not below the frames' width (96)"),
            std::string::npos)
      << out;
  EXPECT_FALSE(std::ifstream(dir + "/wide/depth/000000.exr").good()) << "nothing ran";
  // Grey on grey: SGBM finds no disparity anywhere.
  out.clear();
  ASSERT_EQ(RunCli("stereo --left " + grey + " --right " + grey + common +
                       "/flat --depth-exr --reference sgbm",
                   &out),
            0)
      << out;
  const std::vector<std::string> rows = Lines(dir + "/flat/metrics.csv");
  ASSERT_EQ(rows.size(), 3u);
  EXPECT_EQ(rows[1], "0,000000,,,,,0.000000");
  EXPECT_EQ(rows[2], "1,000001,,,,,0.000000");
}

// A live side-by-side camera faster than the network (here vtest.avi beside itself, 160 frames
// at 40 frames/s sent in real time over TCP as MPEG-TS, which announces no length): with
// --skip-to-latest the newest pair is sent each time the window has room, the pairs in between
// are skipped and counted, and depth ends at the source's last frame. Only for live sources,
// and not with --stride: one line, exit 2.
TEST(StereoCommand, SkipToLatestKeepsUpWithALiveSideBySideCamera) {
  const std::string video = kData + "/vtest.avi";
  if (!std::ifstream(video).good()) GTEST_SKIP() << video << " not found (opencv-doc)";
  if (testing::RunCommand("command -v ffmpeg", nullptr) != 0) GTEST_SKIP() << "no ffmpeg";
  const std::string dir = testing::MakeTempDir("stereo-latest");
  WriteRectifiedPair(dir + "/calib.yml",
                     (cv::Mat_<double>(3, 3) << 700, 0, 384, 0, 700, 288, 0, 0, 1), 0.1);
  std::string out;
  ASSERT_EQ(testing::RunCommand("ffmpeg -nostdin -hide_banner -loglevel error -i " + video +
                                    " -frames:v 160 -filter_complex "
                                    "'[0:v]setpts=0.25*PTS,split[a][b];[a][b]hstack' -r 40 "
                                    "-c:v mjpeg -q:v 3 " + dir + "/sbs.mkv",
                                &out),
            0)
      << out;
  const int port = testing::FreeLoopbackPort();
  ASSERT_GT(port, 0);
  const std::string url = "tcp://127.0.0.1:" + std::to_string(port);
  const std::string cli = "env -u SM4DEPTH_CHECKPOINT " + testing::BinaryDir() + "/sm4depth";
  out.clear();
  const int rc = testing::RunCommand(
      "(" + cli + " stereo --sbs '" + url + "?listen=1' --skip-to-latest --window 1 --calib " +
          dir + "/calib.yml --random-weights tiny --out " + dir + "/o --frames-csv " + dir +
          "/o/f.csv > " + dir + "/latest.log 2>&1; echo $? > " + dir + "/latest.rc) & " +
          testing::WaitUntilListening(port) +
          "ffmpeg -nostdin -hide_banner -loglevel error -re -i " + dir +
          "/sbs.mkv -c:v mpeg2video -q:v 3 -f mpegts " + url + "; wait",
      &out);
  ASSERT_EQ(rc, 0) << out;
  const std::string log = testing::ReadFileBytes(dir + "/latest.log");
  ASSERT_EQ(testing::ReadFileBytes(dir + "/latest.rc"), "0\n") << log;
  const std::vector<std::string> rows = Lines(dir + "/o/f.csv");
  ASSERT_GE(rows.size(), 3u) << log;
  const int n = static_cast<int>(rows.size()) - 1;
  int64_t last = -1;
  for (int i = 1; i <= n; ++i) {
    const int64_t index = std::stoll(rows[i].substr(0, rows[i].find(',')));
    EXPECT_GT(index, last) << "in order";
    EXPECT_NE(rows[i].find(",ok,"), std::string::npos) << rows[i];
    last = index;
  }
  EXPECT_EQ(last, 159) << "depth ends at the source's last frame\n" << log;
  EXPECT_LT(n, 160) << "the network here is slower than 40 frames/s\n" << log;
  EXPECT_NE(log.find("wrote " + std::to_string(n) + " frames"), std::string::npos) << log;
  const std::string skipped = "skipped " + std::to_string(160 - n) +
                              (n == 159 ? " frame" : " frames") + " to keep up with the source";
  EXPECT_NE(log.find(skipped), std::string::npos) << "every frame answered or skipped\n" << log;

  // Files have every frame waiting; --stride does not apply.
  const std::string flags = " --skip-to-latest --calib " + dir + "/calib.yml --random-weights "
                            "tiny --out " + dir + "/bad --depth-exr";
  out.clear();
  EXPECT_EQ(testing::RunCommand(cli + " stereo --left " + video + " --right " + video + flags,
                                &out),
            2)
      << out;
  EXPECT_EQ(out, "sm4depth: --skip-to-latest is for live sources (a camera, or a stream that "
                 "announces no length); " + video + " has all its frames waiting: use --stride "
                 "to skip some\n");
  out.clear();
  EXPECT_EQ(testing::RunCommand(cli + " stereo --sbs " + url + flags + " --stride 2", &out), 2)
      << out;
  EXPECT_EQ(out, "sm4depth: --skip-to-latest sends the newest frame each time: --start and "
                 "--stride do not apply\n");
}

}  // namespace
}  // namespace sm4depth
