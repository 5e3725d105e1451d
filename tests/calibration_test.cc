// Calibration files as OpenCV's samples and ZED cameras write them, rectification and the
// stereo reference's depth and agreement metrics.
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>

#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "sm4depth/calibration.h"
#include "sm4depth/stereo.h"
#include "test_support.h"

namespace sm4depth {
namespace {

const std::string kData = "/usr/share/doc/opencv-doc/examples/data";

#define REQUIRE_OPENCV_DOC()                                                  \
  if (!std::ifstream(kData + "/intrinsics.yml").good()) {                     \
    GTEST_SKIP() << "opencv-doc is not installed (" << kData << " missing)"; \
  }

TEST(Calibration, ReadsTheCalibrationSamplesCameraMatrix) {
  REQUIRE_OPENCV_DOC();
  auto c = ReadCameraCalibration(kData + "/left_intrinsics.yml");
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_NEAR(c->intrinsics().fx, 535.91573396163199, 1e-9);
  EXPECT_NEAR(*c->intrinsics().cy, 235.57082909788173, 1e-9);
  EXPECT_EQ(c->image_size, cv::Size(640, 480));
  EXPECT_TRUE(c->has_distortion());
  EXPECT_EQ(c->distortion.cols, 5);
  // The stereo sample's M1 is a camera matrix too.
  auto m1 = ReadCameraCalibration(kData + "/intrinsics.yml");
  ASSERT_TRUE(m1.ok()) << m1.status();
  EXPECT_NEAR(m1->intrinsics().fx, 534.80326845051309, 1e-9);
}

TEST(Calibration, ScalesToFramesOfAnotherResolutionWithTheSameAspect) {
  REQUIRE_OPENCV_DOC();
  auto c = ReadCameraCalibration(kData + "/left_intrinsics.yml");
  ASSERT_TRUE(c.ok());
  auto s = c->ForImageSize(cv::Size(1280, 960));
  ASSERT_TRUE(s.ok());
  EXPECT_NEAR(s->intrinsics().fx, 2 * c->intrinsics().fx, 1e-9);
  EXPECT_NEAR(*s->intrinsics().cx, (*c->intrinsics().cx + 0.5) * 2 - 0.5, 1e-9);
  auto bad = c->ForImageSize(cv::Size(1280, 720));
  EXPECT_FALSE(bad.ok());
  EXPECT_NE(bad.status().message().find("aspect"), std::string::npos);
}

// A calibration turned with the frames (a video's display rotation) projects each point where
// cv::rotate takes the point's pixel: checked through cv::projectPoints with the full lens
// model (radial and tangential terms, an off-centre principal point), for each quarter turn.
TEST(Calibration, TurnedWithTheFramesItProjectsWhereTheTurnedPixelsAre) {
  CameraCalibration c;
  c.camera_matrix = (cv::Mat_<double>(3, 3) << 610, 0, 300.5, 0, 590, 251.25, 0, 0, 1);
  c.distortion = (cv::Mat_<double>(1, 8) << -0.21, 0.09, 0.004, -0.0031, -0.02, 0.01, 0.002, 0);
  c.image_size = cv::Size(640, 480);
  std::vector<cv::Point3d> points;
  for (double x : {-0.5, -0.1, 0.3, 0.55}) {
    for (double y : {-0.4, 0.05, 0.35}) points.emplace_back(x, y, 1.3);
  }
  std::vector<cv::Point2d> stored;
  cv::projectPoints(points, cv::Vec3d(0, 0, 0), cv::Vec3d(0, 0, 0), c.camera_matrix,
                    c.distortion, stored);
  for (int degrees : {90, 180, 270}) {
    auto r = c.Rotated(degrees, cv::Size());
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_EQ(r->image_size, degrees == 180 ? cv::Size(640, 480) : cv::Size(480, 640));
    // The camera turned with its image: its axes turn the other way round the optical axis.
    std::vector<cv::Point3d> turned;
    for (const cv::Point3d& p : points) {
      turned.push_back(degrees == 90    ? cv::Point3d(-p.y, p.x, p.z)
                       : degrees == 180 ? cv::Point3d(-p.x, -p.y, p.z)
                                        : cv::Point3d(p.y, -p.x, p.z));
    }
    std::vector<cv::Point2d> got;
    cv::projectPoints(turned, cv::Vec3d(0, 0, 0), cv::Vec3d(0, 0, 0), r->camera_matrix,
                      r->distortion, got);
    for (size_t i = 0; i < points.size(); ++i) {
      // Where cv::rotate moves pixel (u, v) of the 640 x 480 image.
      const double u = stored[i].x, v = stored[i].y;
      const cv::Point2d want = degrees == 90    ? cv::Point2d(479 - v, u)
                               : degrees == 180 ? cv::Point2d(639 - u, 479 - v)
                                                : cv::Point2d(v, 639 - u);
      EXPECT_NEAR(got[i].x, want.x, 1e-9) << degrees << " point " << i;
      EXPECT_NEAR(got[i].y, want.y, 1e-9) << degrees << " point " << i;
    }
  }
  // The size the caller gives stands in for a file without one.
  CameraCalibration unsized = c;
  unsized.image_size = cv::Size();
  auto r = unsized.Rotated(90, cv::Size(640, 480));
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->intrinsics().cx, 479 - 251.25);
  EXPECT_EQ(r->image_size, cv::Size());
  EXPECT_EQ(c.Rotated(45, cv::Size()).status().message(),
            "a calibration turns by 0, 90, 180 or 270 degrees, not 45");
  CameraCalibration prism = c;
  prism.distortion = cv::Mat::zeros(1, 12, CV_64F);
  prism.distortion.at<double>(9) = 0.001;
  EXPECT_FALSE(prism.Rotated(90, cv::Size()).ok());
}

TEST(Calibration, MissingOrBrokenFilesSayWhatIsWrong) {
  const std::string dir = testing::MakeTempDir("calib");
  testing::WriteFileBytes(dir + "/nomatrix.yml", "%YAML:1.0\nimage_width: 640\n");
  auto a = ReadCameraCalibration(dir + "/nomatrix.yml");
  ASSERT_FALSE(a.ok());
  EXPECT_NE(a.status().message().find("no camera matrix"), std::string::npos) << a.status();
  auto b = ReadCameraCalibration(dir + "/absent.yml");
  EXPECT_FALSE(b.ok());
  testing::WriteFileBytes(dir + "/garbage.yml", "this: [is not: {yaml");
  EXPECT_FALSE(ReadCameraCalibration(dir + "/garbage.yml").ok());
  testing::WriteFileBytes(dir + "/k2x2.yml",
                          "%YAML:1.0\nK: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n"
                          "   data: [ 1., 0., 0., 1. ]\n");
  auto c = ReadCameraCalibration(dir + "/k2x2.yml");
  ASSERT_FALSE(c.ok());
  EXPECT_NE(c.status().message().find("not 3x3"), std::string::npos);
  // A mono file is not a stereo calibration.
  auto s = ReadStereoCalibration(dir + "/k2x2.yml");
  EXPECT_FALSE(s.ok());
  // An empty file says so (FileStorage's own word for it was "(buf)").
  testing::WriteFileBytes(dir + "/empty.yml", "");
  auto e = ReadCameraCalibration(dir + "/empty.yml");
  ASSERT_FALSE(e.ok());
  EXPECT_EQ(e.status().message(), "calibration " + dir + "/empty.yml: the file is empty (an "
                                  "OpenCV YAML/XML calibration was expected)");
  EXPECT_FALSE(ReadStereoCalibration(dir + "/empty.yml").ok());
}

TEST(Calibration, StereoFromIntrinsicsAndExtrinsicsFiles) {
  REQUIRE_OPENCV_DOC();
  const std::string dir = testing::MakeTempDir("calib-stereo");
  {
    cv::FileStorage fs(dir + "/extrinsics.yml", cv::FileStorage::WRITE);
    fs << "R" << cv::Mat::eye(3, 3, CV_64F);
    fs << "T" << (cv::Mat_<double>(3, 1) << -3.3, 0.02, 0.01);
  }
  auto no_rt = ReadStereoCalibration(kData + "/intrinsics.yml");
  ASSERT_FALSE(no_rt.ok());
  EXPECT_NE(no_rt.status().message().find("extrinsics"), std::string::npos);
  auto s = ReadStereoCalibration(kData + "/intrinsics.yml", dir + "/extrinsics.yml", 0.025);
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_NEAR(s->T.at<double>(0), -3.3 * 0.025, 1e-12);
  EXPECT_NEAR(s->right.intrinsics().fx, 534.80326845051309, 1e-9);
}

TEST(Calibration, ZedConfForTheFramesResolution) {
  const std::string dir = testing::MakeTempDir("zed");
  testing::WriteFileBytes(dir + "/SN12345.conf",
                          "[LEFT_CAM_HD]\nfx=700.1\nfy=700.2\ncx=640.5\ncy=360.25\nk1=-0.17\n"
                          "k2=0.02\np1=0\np2=0\nk3=0\n\n"
                          "[RIGHT_CAM_HD]\nfx=699.9\nfy=700.0\ncx=641\ncy=359\nk1=-0.16\n"
                          "k2=0.02\np1=0\np2=0\nk3=0\n\n"
                          "[LEFT_CAM_VGA]\nfx=350\nfy=350\ncx=336\ncy=188\n\n"
                          "[RIGHT_CAM_VGA]\nfx=350\nfy=350\ncx=336\ncy=188\n\n"
                          "[STEREO]\nBaseline=119.9\nTY=0.1\nTZ=-0.2\nCV_HD=0.003\nRX_HD=0.001\n"
                          "RZ_HD=-0.0005\n");
  auto s = ReadZedCalibration(dir + "/SN12345.conf", cv::Size(1280, 720));
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_DOUBLE_EQ(s->left.intrinsics().fx, 700.1);
  EXPECT_DOUBLE_EQ(*s->left.intrinsics().cy, 360.25);
  EXPECT_DOUBLE_EQ(s->left.distortion.at<double>(0), -0.17);
  EXPECT_NEAR(s->T.at<double>(0), -0.1199, 1e-12);  // millimetres to metres, ZED's sign
  EXPECT_NEAR(s->T.at<double>(1), 0.0001, 1e-12);
  cv::Mat rvec;
  cv::Rodrigues(s->R, rvec);
  EXPECT_NEAR(rvec.at<double>(1), 0.003, 1e-9);
  auto vga = ReadZedCalibration(dir + "/SN12345.conf", cv::Size(672, 376));
  ASSERT_TRUE(vga.ok()) << vga.status();
  EXPECT_DOUBLE_EQ(vga->left.intrinsics().fx, 350);
  auto odd = ReadZedCalibration(dir + "/SN12345.conf", cv::Size(800, 600));
  EXPECT_FALSE(odd.ok());
  auto missing = ReadZedCalibration(dir + "/SN12345.conf", cv::Size(1920, 1080));
  ASSERT_FALSE(missing.ok());
  EXPECT_NE(missing.status().message().find("LEFT_CAM_FHD"), std::string::npos);
  // A per-resolution value that is not a number is an error (it fell back to the plain key).
  std::string text = testing::ReadFileBytes(dir + "/SN12345.conf");
  text.replace(text.find("RX_HD=0.001"), 11, "RX_HD=0.01x");
  text += "RX=0.5\n";
  testing::WriteFileBytes(dir + "/SN12345.conf", text);
  auto bad = ReadZedCalibration(dir + "/SN12345.conf", cv::Size(1280, 720));
  ASSERT_FALSE(bad.ok());
  EXPECT_NE(bad.status().message().find("[STEREO] rx_hd is not a number"), std::string::npos)
      << bad.status();
}

TEST(StereoReference, SgbmDepthOfTheAloePairMatchesItsGroundTruthDisparity) {
  REQUIRE_OPENCV_DOC();
  cv::Mat left = cv::imread(kData + "/aloeL.jpg"), right = cv::imread(kData + "/aloeR.jpg");
  cv::Mat gt = cv::imread(kData + "/aloeGT.png", cv::IMREAD_GRAYSCALE);
  ASSERT_FALSE(left.empty() || right.empty() || gt.empty());
  // Middlebury 2006 full size: rectified, f = 3740 px, baseline 160 mm.
  StereoCalibration cal;
  cal.left.camera_matrix = (cv::Mat_<double>(3, 3) << 3740, 0, 641, 0, 3740, 555, 0, 0, 1);
  cal.right.camera_matrix = cal.left.camera_matrix.clone();
  cal.R = cv::Mat::eye(3, 3, CV_64F);
  cal.T = (cv::Mat_<double>(3, 1) << -0.16, 0, 0);
  auto rect = StereoRectifier::Create(cal, left.size());
  ASSERT_TRUE(rect.ok()) << rect.status();
  EXPECT_NEAR(rect->baseline_m(), 0.16, 1e-9);
  EXPECT_NEAR(rect->left_intrinsics().fx, 3740, 1.0);
  cv::Mat l, r;
  rect->Rectify(left, right, &l, &r);
  auto depth = SgbmDepth(l, r, rect->left_intrinsics().fx, rect->baseline_m(), SgbmOptions());
  ASSERT_TRUE(depth.ok()) << depth.status();
  // Depth from the ground-truth disparity, where it is known.
  cv::Mat gt_depth(gt.size(), CV_32F, cv::Scalar(0));
  for (int y = 0; y < gt.rows; ++y) {
    for (int x = 0; x < gt.cols; ++x) {
      const uchar d = gt.at<uchar>(y, x);
      if (d > 0) gt_depth.at<float>(y, x) = static_cast<float>(3740 * 0.16 / d);
    }
  }
  DepthAgreement a = CompareDepth(*depth, gt_depth);
  EXPECT_GT(a.valid_fraction, 0.4);
  EXPECT_NEAR(a.scale_ratio, 1.0, 0.03) << "f * B / disparity";
  EXPECT_GT(a.delta1, 0.9);
  for (int y = 0; y < depth->rows; ++y) {
    for (int x = 0; x < depth->cols; ++x) ASSERT_TRUE(std::isfinite(depth->at<float>(y, x)));
  }
}

TEST(StereoReference, AgreementMetricsOnKnownMaps) {
  cv::Mat ref(10, 10, CV_32F, cv::Scalar(2.0f));
  cv::Mat pred = ref * 1.1;
  pred.at<float>(0, 0) = 0;                  // invalid prediction: left out
  ref.at<float>(9, 9) = 0;                   // invalid reference: left out
  DepthAgreement a = CompareDepth(pred, ref);
  EXPECT_EQ(a.valid_pixels, 98);
  EXPECT_NEAR(a.abs_rel, 0.1, 1e-6);
  EXPECT_NEAR(a.rmse, 0.2, 1e-5);
  EXPECT_NEAR(a.scale_ratio, 1.1, 1e-6);
  EXPECT_DOUBLE_EQ(a.delta1, 1.0);
  EXPECT_NEAR(a.valid_fraction, 0.98, 1e-12);
  cv::Mat far = ref * 2.0;  // 2x: outside delta1
  EXPECT_DOUBLE_EQ(CompareDepth(far, ref).delta1, 0.0);
}

TEST(StereoReference, PlotHasTheRequestedSizeAndInk) {
  cv::Mat plot = PlotSeries({0, 1, 2, 3}, {1.0, 2.5, 0.5, 3.0}, "t", "frame", "RMSE (m)");
  EXPECT_EQ(plot.size(), cv::Size(800, 480));
  cv::Mat grey;
  cv::cvtColor(plot, grey, cv::COLOR_BGR2GRAY);
  EXPECT_GT(cv::countNonZero(grey < 128), 1000) << "axes, ticks, labels and the line";
}

}  // namespace
}  // namespace sm4depth
