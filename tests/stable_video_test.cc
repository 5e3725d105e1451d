// Stable video depth end to end: the stabiliser inside the network's pass (DepthModel), its
// order across a batch, the service's per-stream state and its wire options, the video
// command in process and through a server, and the measurements on opencv-doc's vtest.avi with
// the parity fixture's weights (flicker, smear on moving pixels, a scene cut into Megamind.avi).
// The weights are not trained: these show the mechanism (docs/STABLE_VIDEO.md).
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <sstream>

#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "nlohmann/json.hpp"
#include "server_process.h"
#include "service_test_support.h"
#include "sm4depth/client.h"
#include "sm4depth/depth_model.h"
#include "sm4depth/embedded.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/video_stabilizer.h"
#include "test_support.h"

namespace sm4depth {
namespace {

const std::string kData = "/usr/share/doc/opencv-doc/examples/data";
const std::string kVideo = kData + "/vtest.avi";
const std::string kCutVideo = kData + "/Megamind.avi";
constexpr char kWeights[] = "tiny:11";

#define REQUIRE_VIDEOS()                                                                    \
  if (!std::ifstream(kVideo).good() || !std::ifstream(kCutVideo).good()) {                  \
    GTEST_SKIP() << kVideo << " or " << kCutVideo << " not found (Debian's opencv-doc)";     \
  }

// The first n frames of a video (BGR), resized to `size` when given.
std::vector<cv::Mat> ReadFrames(const std::string& path, int n, cv::Size size = {}) {
  std::vector<cv::Mat> frames;
  cv::VideoCapture cap(path, cv::CAP_FFMPEG);
  for (cv::Mat m; static_cast<int>(frames.size()) < n && cap.read(m);) {
    if (size.area() > 0 && m.size() != size) cv::resize(m, m, size, 0, 0, cv::INTER_AREA);
    frames.push_back(m.clone());
  }
  return frames;
}

cv::Mat Aligned(const cv::Mat& bgr, double f = 700) {
  auto alignment = ComputeFovAlignment(bgr.cols, bgr.rows, Intrinsics(f, f));
  EXPECT_TRUE(alignment.ok()) << alignment.status();
  if (!alignment.ok()) return cv::Mat();
  auto a = AlignImage(bgr, PixelOrder::kBgr, *alignment);
  EXPECT_TRUE(a.ok()) << a.status();
  return a.ok() ? *a : cv::Mat();
}

bool BitEqual(const cv::Mat& a, const cv::Mat& b) {
  return a.size() == b.size() && a.type() == b.type() &&
         std::memcmp(a.data, b.data, a.total() * a.elemSize()) == 0;
}

double MaxRelative(const std::vector<float>& a, const std::vector<float>& b) {
  double m = 0;
  for (size_t i = 0; i < a.size() && i < b.size(); ++i) {
    m = std::max(m, std::abs(static_cast<double>(a[i]) - b[i]) / std::max(1e-6f, std::abs(b[i])));
  }
  return m;
}

std::unique_ptr<DepthModel> TinyModel() {
  ModelOptions mo;
  auto m = DepthModel::CreateRandom(kWeights, mo);
  EXPECT_TRUE(m.ok()) << m.status();
  return m.ok() ? std::move(*m) : nullptr;
}

// ---- Inside the network's pass ----------------------------------------------------------------

TEST(StableVideo, OffIsThePlainNetworkAndOnlyTheStabilisedImageChanges) {
  REQUIRE_VIDEOS();
  auto model = TinyModel();
  ASSERT_NE(model, nullptr);
  const auto frames = ReadFrames(kVideo, 40);
  ASSERT_EQ(frames.size(), 40u);
  const cv::Mat a = Aligned(frames[0]), b = Aligned(frames[20]), c = Aligned(frames[39]);
  auto plain = model->Predict({a, b});
  auto plain_c = model->Predict({c});
  ASSERT_TRUE(plain.ok() && plain_c.ok());
  EXPECT_FALSE((*plain)[0].stabilization);

  StabilizerOptions so;
  so.pixels = false;  // the scale part alone: its centres are checked exactly below
  so.max_domain_divergence = so.max_median_jump = so.max_histogram_distance = 0;  // no resets
  VideoStabilizer stabilizer(so);
  std::vector<PredictOptions> po(2);
  po[0].stabilizer = &stabilizer;
  auto first = model->Predict({a, b}, po);
  ASSERT_TRUE(first.ok());
  // A stream's first frame is the plain network's, and the other image of the batch is
  // untouched: both bit for bit.
  ASSERT_TRUE((*first)[0].stabilization);
  EXPECT_TRUE((*first)[0].stabilization->reset);
  EXPECT_EQ((*first)[0].stabilization->reset_reason, "first frame");
  EXPECT_TRUE(BitEqual((*first)[0].depth, (*plain)[0].depth));
  EXPECT_TRUE(BitEqual((*first)[1].depth, (*plain)[1].depth));
  EXPECT_FALSE((*first)[1].stabilization);

  // The next frame of the stream decodes with the average of the log-centres.
  std::vector<PredictOptions> one(1);
  one[0].stabilizer = &stabilizer;
  auto second = model->Predict({c}, one);
  ASSERT_TRUE(second.ok());
  const auto& rep = *(*second)[0].stabilization;
  EXPECT_FALSE(rep.reset) << rep.reset_reason;
  EXPECT_TRUE(rep.scale_applied);
  const double alpha = 1 - std::pow(0.5, 1 / so.half_life_frames);
  std::vector<float> expected;
  const auto& c0 = (*plain)[0].bin_centers;
  const auto& c1 = (*plain_c)[0].bin_centers;
  ASSERT_EQ(c0.size(), c1.size());
  for (size_t i = 0; i < c0.size(); ++i) {
    const double l0 = std::log(std::max(c0[i], 1e-3f)), l1 = std::log(std::max(c1[i], 1e-3f));
    expected.push_back(static_cast<float>(std::exp(l0 + alpha * (l1 - l0))));
  }
  EXPECT_LE(MaxRelative((*second)[0].bin_centers, expected), 1e-5);
  EXPECT_GT(MaxRelative(c1, expected), 1e-3) << "frames 0 and 39 should differ in scale";
  std::vector<float> ref((*plain_c)[0].depth.begin<float>(), (*plain_c)[0].depth.end<float>());
  EXPECT_GT(testing::CompareRelative((*second)[0].depth, ref).mean, 1e-4)
      << "the decoder did not use the stabilised centres";
  EXPECT_NEAR(rep.raw_median_m, [&] {
    std::vector<float> v = c1;
    std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
    return v[v.size() / 2];
  }(), 1e-4);
}

TEST(StableVideo, FramesOfOneStreamSharingABatchAreStabilisedInStreamOrder) {
  REQUIRE_VIDEOS();
  auto model = TinyModel();
  ASSERT_NE(model, nullptr);
  const auto frames = ReadFrames(kVideo, 60);
  std::vector<cv::Mat> batch = {Aligned(frames[0]), Aligned(frames[30]), Aligned(frames[59])};
  StabilizerOptions so;
  so.max_domain_divergence = so.max_median_jump = so.max_histogram_distance = 0;
  VideoStabilizer together(so), apart(so);
  std::vector<PredictOptions> po(3);
  for (auto& o : po) o.stabilizer = &together;
  auto joint = model->Predict(batch, po);
  ASSERT_TRUE(joint.ok());
  for (size_t i = 0; i < batch.size(); ++i) {
    std::vector<PredictOptions> one(1);
    one[0].stabilizer = &apart;
    auto single = model->Predict({batch[i]}, one);
    ASSERT_TRUE(single.ok());
    EXPECT_LE(MaxRelative((*joint)[i].bin_centers, (*single)[0].bin_centers), 1e-4) << i;
    std::vector<float> ref((*single)[0].depth.begin<float>(), (*single)[0].depth.end<float>());
    EXPECT_LE(testing::CompareRelative((*joint)[i].depth, ref).mean, 1e-4) << i;
  }
}

// ---- The service: per-stream state and the wire options ------------------------------------

v1::DepthRequest StableRequest(uint64_t id, const cv::Mat& bgr, double half_life = 8) {
  v1::DepthRequest r = testing::GoodRequest(id, bgr, 700);
  r.set_timestamp_us(static_cast<int64_t>(id) * 100000);
  r.mutable_stabilization()->set_scale(true);
  r.mutable_stabilization()->set_pixels(true);
  r.mutable_stabilization()->set_half_life_frames(half_life);
  return r;
}

TEST(StableVideo, AStreamKeepsItsStabiliserAndBadOrChangedOptionsFailAlone) {
  REQUIRE_VIDEOS();
  auto server = testing::StartTestServer(testing::TestServerOptions());
  ASSERT_NE(server, nullptr);
  auto stub = v1::DepthService::NewStub(testing::Channel(server->port()));
  const auto frames = ReadFrames(kVideo, 6, cv::Size(384, 288));
  grpc::ClientContext ctx;
  auto stream = stub->StreamDepth(&ctx);
  std::vector<v1::DepthRequest> requests;
  requests.push_back(StableRequest(0, frames[0]));
  requests.push_back(StableRequest(1, frames[1]));
  requests.push_back(StableRequest(2, frames[2], 3));  // other options: refused
  requests.push_back(testing::GoodRequest(3, frames[3], 700));  // none: the stream's
  requests.back().set_timestamp_us(300000);
  requests.push_back(StableRequest(4, frames[4]));
  requests.back().set_timestamp_us(4000000);  // a 3.7 s gap
  for (const auto& r : requests) ASSERT_TRUE(stream->Write(r));
  stream->WritesDone();
  std::vector<v1::DepthResponse> got;
  for (v1::DepthResponse resp; stream->Read(&resp);) got.push_back(resp);
  ASSERT_TRUE(stream->Finish().ok());
  ASSERT_EQ(got.size(), 5u);
  EXPECT_EQ(got[0].status().code(), 0);
  EXPECT_TRUE(got[0].stabilization().reset());
  EXPECT_EQ(got[0].stabilization().reset_reason(), "first frame");
  EXPECT_EQ(got[1].status().code(), 0);
  EXPECT_FALSE(got[1].stabilization().reset());
  EXPECT_TRUE(got[1].stabilization().scale_applied());
  EXPECT_TRUE(got[1].stabilization().pixels_applied());
  EXPECT_GT(got[1].stabilization().raw_median_m(), 0);
  EXPECT_EQ(got[2].status().code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(got[2].status().message().find("differ from the ones this stream started with"),
            std::string::npos)
      << got[2].status().message();
  EXPECT_EQ(got[3].status().code(), 0);
  EXPECT_TRUE(got[3].has_stabilization()) << "a request without options is the stream's";
  EXPECT_FALSE(got[3].stabilization().reset());
  EXPECT_EQ(got[4].status().code(), 0);
  EXPECT_EQ(got[4].stabilization().reset_reason(), "gap");

  // Options that make no sense fail each frame with the reason; the stream goes on.
  grpc::ClientContext ctx2;
  auto bad = stub->StreamDepth(&ctx2);
  v1::DepthRequest r = StableRequest(0, frames[0], 0);
  ASSERT_TRUE(bad->Write(r));
  r = StableRequest(1, frames[1]);
  r.mutable_stabilization()->set_blend(1.5);
  ASSERT_TRUE(bad->Write(r));
  r = StableRequest(2, frames[2]);
  r.mutable_stabilization()->set_scale(false);
  r.mutable_stabilization()->set_pixels(false);
  ASSERT_TRUE(bad->Write(r));
  ASSERT_TRUE(bad->Write(testing::GoodRequest(3, frames[3], 700)));
  bad->WritesDone();
  got.clear();
  for (v1::DepthResponse resp; bad->Read(&resp);) got.push_back(resp);
  ASSERT_TRUE(bad->Finish().ok());
  ASSERT_EQ(got.size(), 4u);
  for (int i = 0; i < 3; ++i) EXPECT_EQ(got[i].status().code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(got[0].status().message().find("half_life_frames"), std::string::npos);
  EXPECT_NE(got[1].status().message().find("blend"), std::string::npos);
  EXPECT_NE(got[2].status().message().find("neither scale nor pixels"), std::string::npos);
  EXPECT_EQ(got[3].status().code(), 0);
  EXPECT_FALSE(got[3].has_stabilization()) << "no stabiliser was started";

  // A stream without options is not stabilised, and a unary call is always a first frame.
  grpc::ClientContext ctx3;
  v1::DepthResponse unary;
  ASSERT_TRUE(stub->EstimateDepth(&ctx3, StableRequest(0, frames[0]), &unary).ok());
  EXPECT_EQ(unary.status().code(), 0);
  EXPECT_EQ(unary.stabilization().reset_reason(), "first frame");
  EXPECT_TRUE(testing::WaitFor([&] { return testing::NothingLeaked(*server); },
                               std::chrono::seconds(10)));
}

// ---- The video command ------------------------------------------------------------------------

std::string Cli() { return "env -u SM4DEPTH_CHECKPOINT " + testing::BinaryDir() + "/sm4depth"; }

std::vector<std::vector<std::string>> ReadCsv(const std::string& path) {
  std::vector<std::vector<std::string>> rows;
  std::stringstream ss(testing::ReadFileBytes(path));
  for (std::string line; std::getline(ss, line);) {
    std::vector<std::string> cells;
    std::stringstream ls(line);
    for (std::string cell; std::getline(ls, cell, ',');) cells.push_back(cell);
    if (!line.empty() && line.back() == ',') cells.push_back("");
    rows.push_back(cells);
  }
  return rows;
}

int Column(const std::vector<std::string>& header, const std::string& name) {
  auto it = std::find(header.begin(), header.end(), name);
  return it == header.end() ? -1 : static_cast<int>(it - header.begin());
}

TEST(StableVideo, VideoCommandInProcessAndThroughAServerAgree) {
  REQUIRE_VIDEOS();
  testing::ServerProcess server({"--random-weights", kWeights}, "stable");
  ASSERT_TRUE(server.ok()) << server.log();
  const std::string dir = testing::MakeTempDir("stable_video");
  const std::string args = " " + kVideo + " --fx 700 --fy 700 --max-frames 12 --stabilize";
  std::string out;
  ASSERT_EQ(testing::RunCommand(Cli() + " video" + args + " --server " + server.address() +
                                    " --frames-csv " + dir + "/remote.csv --out " + dir +
                                    "/remote 2>&1",
                                &out),
            0)
      << out;
  ASSERT_EQ(testing::RunCommand(Cli() + " video" + args + " --random-weights " + kWeights +
                                    " --frames-csv " + dir + "/local.csv --out " + dir +
                                    "/local 2>&1",
                                &out),
            0)
      << out;
  ASSERT_EQ(testing::RunCommand(Cli() + " video " + kVideo +
                                    " --fx 700 --fy 700 --max-frames 12 --random-weights " +
                                    kWeights + " --frames-csv " + dir + "/plain.csv --out " +
                                    dir + "/plain 2>&1",
                                &out),
            0)
      << out;
  auto remote = ReadCsv(dir + "/remote.csv"), local = ReadCsv(dir + "/local.csv"),
       plain = ReadCsv(dir + "/plain.csv");
  ASSERT_EQ(remote.size(), 13u);
  ASSERT_EQ(local.size(), 13u);
  ASSERT_EQ(plain.size(), 13u);
  const auto& h = remote[0];
  const int raw = Column(h, "raw_scale_m"), used = Column(h, "used_scale_m"),
            reset = Column(h, "reset"), why = Column(h, "reset_reason"),
            median = Column(h, "median_depth_m");
  ASSERT_GE(raw, 0);
  ASSERT_GE(used, 0);
  ASSERT_GE(reset, 0);
  ASSERT_GE(why, 0);
  for (size_t i = 1; i < remote.size(); ++i) {
    SCOPED_TRACE(i);
    EXPECT_NEAR(std::stod(remote[i][raw]), std::stod(local[i][raw]), 1e-3);
    EXPECT_NEAR(std::stod(remote[i][used]), std::stod(local[i][used]), 1e-3);
    EXPECT_NEAR(std::stod(remote[i][median]), std::stod(local[i][median]), 1e-3);
    EXPECT_EQ(remote[i][reset], local[i][reset]);
    EXPECT_EQ(remote[i][reset], i == 1 ? "1" : "0");
    EXPECT_EQ(remote[i][why], i == 1 ? "first frame" : "");
    EXPECT_EQ(plain[i][raw], "") << "not stabilised: no scale columns";
  }
  // The first frame is the plain network's; later ones differ (the filter is on).
  EXPECT_EQ(local[1][median], plain[1][median]);
  int differing = 0;
  for (size_t i = 2; i < local.size(); ++i) differing += local[i][median] != plain[i][median];
  EXPECT_GT(differing, 0);
}

// Every 15th frame of a 10 fps video is 1.5 s from the last: each one reset ("gap").
TEST(StableVideo, AStrideIsNotAGap) {
  REQUIRE_VIDEOS();
  const std::string dir = testing::MakeTempDir("stable_stride");
  std::string out;
  ASSERT_EQ(testing::RunCommand(Cli() + " video " + kVideo +
                                    " --fx 700 --fy 700 --stride 15 --max-frames 5 --stabilize"
                                    " --random-weights " + kWeights + " --frames-csv " + dir +
                                    "/f.csv --out " + dir + " 2>&1",
                                &out),
            0)
      << out;
  auto csv = ReadCsv(dir + "/f.csv");
  ASSERT_EQ(csv.size(), 6u);
  const int reset = Column(csv[0], "reset"), why = Column(csv[0], "reset_reason");
  ASSERT_GE(why, 0);
  for (size_t i = 1; i < csv.size(); ++i) {
    EXPECT_EQ(csv[i][reset], i == 1 ? "1" : "0") << i << ": " << csv[i][why];
  }
}

TEST(StableVideo, BadStabilizeFlagsGiveOneLineAndExitCode2) {
  REQUIRE_VIDEOS();
  const std::string dir = testing::MakeTempDir("stable_flags");
  const std::string base = Cli() + " video " + kVideo + " --fx 700 --fy 700 --max-frames 2 " +
                           "--random-weights " + kWeights + " --frames-csv " + dir +
                           "/f.csv --out " + dir;
  for (const std::string& bad :
       {std::string(" --stabilize=wobble"), std::string(" --half-life 4"),
        std::string(" --stabilize --half-life 0"), std::string(" --stabilize --blend 1"),
        std::string(" --blend 0.5")}) {
    SCOPED_TRACE(bad);
    std::string out;
    EXPECT_EQ(testing::RunCommand(base + bad + " 2>&1", &out), 2) << out;
    EXPECT_FALSE(out.empty());
  }
  // --stabilize takes no argument from the next word: the input may follow it.
  std::string out;
  EXPECT_EQ(testing::RunCommand(Cli() + " video --fx 700 --fy 700 --max-frames 2 --random-weights " +
                                    kWeights + " --frames-csv " + dir + "/g.csv --out " + dir +
                                    " --stabilize " + kVideo + " 2>&1",
                                &out),
            0)
      << out;
  EXPECT_EQ(testing::RunCommand(base + " --stabilize=scale --half-life 3 2>&1", &out), 0) << out;
}

// ---- Measurements with the parity fixture's weights ---------------------------------------

TEST(StableVideo, FlickerOnVtestIsHalvedAndMovingPixelsAreNotSmeared) {
  REQUIRE_VIDEOS();
  SM4DEPTH_REQUIRE_FIXTURE(fixture);
  std::string out;
  ASSERT_EQ(testing::RunCommand(testing::BinaryDir() + "/bench_stable_video --video " + kVideo +
                                    " --checkpoint " + fixture + "/checkpoint.pth" +
                                    " --fx 700 --frames 100 2>&1",
                                &out),
            0)
      << out;
  nlohmann::json m = nlohmann::json::parse(out.substr(out.rfind("\n{") + 1), nullptr, false);
  ASSERT_FALSE(m.is_discarded()) << out;
  std::cout << out;
  EXPECT_EQ(m["frames"], 100);
  EXPECT_GT(m["flicker_raw"].get<double>(), 0);
  EXPECT_LE(m["flicker_ratio"].get<double>(), 0.5) << out;
  EXPECT_LE(m["moving_pixel_change"].get<double>(), 0.01) << out;
  EXPECT_EQ(m["resets"], nlohmann::json::array({"0: first frame"})) << "no false cuts";
}

TEST(StableVideo, ACutResetsAtOnceAndItsFrameIsThePlainNetworks) {
  REQUIRE_VIDEOS();
  SM4DEPTH_REQUIRE_FIXTURE(fixture);
  std::vector<cv::Mat> frames = ReadFrames(kVideo, 20);
  ASSERT_EQ(frames.size(), 20u);
  // Megamind.avi opens with a few frames that change wholesale (a cut of its own at frame 1):
  // its frames from 10 on are one scene.
  const auto cut = ReadFrames(kCutVideo, 18, frames[0].size());
  ASSERT_EQ(cut.size(), 18u);
  frames.insert(frames.end(), cut.begin() + 10, cut.end());
  EmbeddedOptions eo;
  eo.checkpoint = fixture + "/checkpoint.pth";
  auto backend = CreateEmbeddedBackend(eo);
  ASSERT_TRUE(backend.ok()) << backend.status();
  auto run = [&](std::optional<StabilizerOptions> so) {
    SessionOptions opts;
    opts.window = static_cast<int>(frames.size());
    opts.request.stabilize = so;
    auto session = (*backend)->OpenSession(opts);
    EXPECT_TRUE(session.ok());
    for (size_t i = 0; i < frames.size(); ++i) {
      DepthFrame f;
      f.image = frames[i];
      f.intrinsics = Intrinsics(700, 700);
      f.timestamp_us = static_cast<int64_t>(i) * 100000;  // no gap at the cut: the images say it
      EXPECT_TRUE((*session)->Send(f).ok());
    }
    EXPECT_TRUE((*session)->Close().ok());
    std::vector<DepthResult> results;
    while (auto r = (*session)->Next()) results.push_back(std::move(*r));
    return results;
  };
  auto plain = run(std::nullopt);
  auto stable = run(StabilizerOptions{});
  ASSERT_EQ(plain.size(), frames.size());
  ASSERT_EQ(stable.size(), frames.size());
  for (size_t i = 0; i < frames.size(); ++i) {
    SCOPED_TRACE(i);
    ASSERT_TRUE(plain[i].ok() && stable[i].ok()) << plain[i].status << stable[i].status;
    ASSERT_TRUE(stable[i].stabilization);
    const bool expect_reset = i == 0 || i == 20;
    EXPECT_EQ(stable[i].stabilization->reset, expect_reset)
        << stable[i].stabilization->reset_reason;
    if (expect_reset) {
      EXPECT_TRUE(BitEqual(stable[i].depth, plain[i].depth)) << "a reset frame is the plain one";
    }
  }
  EXPECT_NE(stable[20].stabilization->reset_reason, "first frame");
  EXPECT_FALSE(BitEqual(stable[21].depth, plain[21].depth)) << "stabilised again after the cut";
}

}  // namespace
}  // namespace sm4depth
