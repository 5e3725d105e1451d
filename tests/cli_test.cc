// The `sm4depth` binary end to end: offline infer against the parity fixture, convert, info,
// and a one-line error with exit code 2 for every kind of bad argument or input.
#include <gtest/gtest.h>

#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <fstream>

#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <nlohmann/json.hpp>

#include "sm4depth/depth_encoding.h"
#include "sm4depth/depth_model.h"
#include "test_support.h"

namespace sm4depth {
namespace {

using testing::RunCommand;

std::string Cli() { return testing::BinaryDir() + "/sm4depth"; }

struct Result {
  int code;
  std::string output;
};

Result RunCli(const std::string& args) {
  Result r;
  r.code = RunCommand("env -u SM4DEPTH_CHECKPOINT " + Cli() + " " + args, &r.output);
  return r;
}

const std::string& Tmp() {
  static const std::string dir = testing::MakeTempDir("cli");
  return dir;
}

void ExpectBadInput(const std::string& args, const std::string& message_part) {
  Result r = RunCli(args);
  EXPECT_EQ(r.code, 2) << args << "\n" << r.output;
  EXPECT_NE(r.output.find(message_part), std::string::npos) << args << "\n" << r.output;
  EXPECT_EQ(std::count(r.output.begin(), r.output.end(), '\n'), 1) << "one line: " << r.output;
}

TEST(CliInfer, AlignedFrameMatchesTheFixtureEndToEnd) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  for (const char* ckpt : {"checkpoint.pth", "model.safetensors"}) {
    const std::string out = Tmp() + "/aloe_" + ckpt + ".pfm";
    Result r = RunCli("infer --checkpoint " + dir + "/" + ckpt + " --image " + dir +
                   "/aloe_left.png --fx 1000 --fy 1000 --frame aligned --out " + out);
    ASSERT_EQ(r.code, 0) << r.output;
    auto depth = ReadDepthFile(out);
    ASSERT_TRUE(depth.ok()) << depth.status();
    ASSERT_EQ(depth->size(), cv::Size(564, 424));
    auto e = testing::CompareRelative(*depth, testing::ReadFloats(dir + "/depth.f32"));
    EXPECT_LE(e.mean, 1e-5) << ckpt;
    EXPECT_LE(e.max, 5e-4) << ckpt;
  }
}

TEST(CliInfer, Bf16WhereTheCpuHasItAndAClearErrorWhereNot) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  const std::string out = Tmp() + "/aloe_bf16.pfm";
  const std::string args = " infer --checkpoint " + dir + "/checkpoint.pth --image " + dir +
                           "/aloe_left.png --fx 1000 --fy 1000 --frame aligned --precision bf16"
                           " --out " + out + " --json " + out + ".json";
  std::string output;
  int code = RunCommand("env SM4DEPTH_DISABLE_CPU_BF16=1 " + Cli() + args, &output);
  EXPECT_EQ(code, 2) << output;
  EXPECT_NE(output.find("bf16 needs a CPU with AVX512-BF16 or AMX"), std::string::npos) << output;
  EXPECT_EQ(std::count(output.begin(), output.end(), '\n'), 1) << output;
  if (!CpuSupportsBf16()) GTEST_SKIP() << "this CPU has neither AVX512-BF16 nor AMX";
  code = RunCommand(Cli() + args, &output);
  ASSERT_EQ(code, 0) << output;
  auto depth = ReadDepthFile(out);
  ASSERT_TRUE(depth.ok()) << depth.status();
  auto e = testing::CompareRelative(*depth, testing::ReadFloats(dir + "/depth.f32"));
  EXPECT_LE(e.mean, 0.01);  // precision_test holds the bf16 accuracy check proper
  const auto meta = nlohmann::json::parse(testing::ReadFileBytes(out + ".json"), nullptr, false);
  ASSERT_FALSE(meta.is_discarded());
  EXPECT_EQ(meta.at("model").at("precision").get<std::string>(), "bf16");
}

TEST(CliInfer, OriginalFrameWithJsonPngExrAndPreview) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  const std::string base = Tmp() + "/orig";
  Result r = RunCli("infer --checkpoint " + dir + "/checkpoint.pth --image " + dir +
                 "/aloe_left.png --fx 1000 --fy 1000 --out " + base + ".exr --json " + base +
                 ".json --colorize " + base + "_preview.png --mask " + base + "_mask.png");
  ASSERT_EQ(r.code, 0) << r.output;
  auto depth = ReadDepthFile(base + ".exr");
  ASSERT_TRUE(depth.ok());
  ASSERT_EQ(depth->size(), cv::Size(1282, 1110));
  auto e = testing::CompareRelative(*depth, testing::ReadFloats(dir + "/depth_original.f32"));
  EXPECT_LE(e.mean, 1e-5);
  EXPECT_LE(e.max, 5e-4);

  const auto meta = nlohmann::json::parse(testing::ReadFileBytes(base + ".json"), nullptr, false);
  ASSERT_FALSE(meta.is_discarded());
  const auto& probs = meta.at("range_domain_probabilities");
  ASSERT_EQ(probs.size(), 4u);
  double sum = 0;
  for (const auto& p : probs) sum += p.get<double>();
  EXPECT_NEAR(sum, 1.0, 1e-5);
  EXPECT_EQ(meta.at("bin_centers_m").size(), 64u);
  const auto& rect = meta.at("alignment").at("source_rect");
  EXPECT_EQ(rect.at(0).get<int64_t>(), 160);
  EXPECT_EQ(rect.at(2).get<int64_t>(), 982);
  EXPECT_EQ(meta.at("range_domain_upper_bounds_m").at(3).get<double>(), 80.0);
  EXPECT_FALSE(meta.at("model").at("random_weights").get<bool>());
  EXPECT_GT(meta.at("timings_ms").at("network").get<double>(), 0.0);

  cv::Mat preview = cv::imread(base + "_preview.png");
  EXPECT_EQ(preview.size(), cv::Size(1282, 1110));
  // The mask is 255 exactly where the depth is valid (the 982 x 738 window inside the image).
  cv::Mat mask = cv::imread(base + "_mask.png", cv::IMREAD_GRAYSCALE);
  ASSERT_EQ(mask.size(), cv::Size(1282, 1110));
  EXPECT_EQ(cv::countNonZero(mask), 982 * 738);
  EXPECT_EQ(cv::countNonZero(*depth > 0), 982 * 738);

  r = RunCli("infer --checkpoint " + dir + "/checkpoint.pth --image " + dir +
          "/aloe_left.png --fx 1000 --fy 1000 --flip-tta --frame aligned --out " + base + ".png");
  ASSERT_EQ(r.code, 0) << r.output;
  auto png = ReadDepthFile(base + ".png");
  ASSERT_TRUE(png.ok());
  auto flip = testing::ReadFloats(dir + "/depth_flip_tta.f32");
  auto pe = testing::CompareRelative(png->ptr<float>(), flip.data(), flip.size());
  EXPECT_LE(pe.max, 0.5 / 256 / 0.01);  // x256 quantisation on depths of at least ~1 cm
}

TEST(CliInfer, RandomWeightsAreLabelledAndDeterministic) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  const std::string img = dir + "/aloe_left.png";
  auto run = [&](const std::string& spec, const std::string& out) {
    Result r = RunCli("infer --random-weights " + spec + " --image " + img +
                   " --fx 1000 --fy 1000 --frame aligned --out " + out);
    EXPECT_EQ(r.code, 0) << r.output;
    EXPECT_NE(r.output.find("RANDOM WEIGHTS"), std::string::npos) << r.output;
    return testing::ReadFileBytes(out);
  };
  std::string a = run("tiny:3", Tmp() + "/r1.pfm");
  std::string b = run("tiny:3", Tmp() + "/r2.pfm");
  std::string c = run("tiny:4", Tmp() + "/r3.pfm");
  EXPECT_EQ(a, b);
  EXPECT_NE(a, c);
}

TEST(CliErrors, EveryBadArgumentOrInputIsOneLineAndExitCodeTwo) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  const std::string img = " --image " + dir + "/aloe_left.png";
  const std::string ok = " --random-weights tiny" + img + " --fx 1000 --fy 1000";
  const std::string out = " --out " + Tmp() + "/e.pfm";
  ExpectBadInput("infer" + img + " --fx 1000 --fy 1000" + out, "no checkpoint at models/best_ckpt");
  ExpectBadInput("infer --checkpoint " + Tmp() + "/none.pth" + img + " --fx 1000 --fy 1000" + out,
                 "cannot open");
  testing::WriteFileBytes(Tmp() + "/junk.pth", std::string(1000, 'j'));
  ExpectBadInput("infer --checkpoint " + Tmp() + "/junk.pth" + img + " --fx 1000 --fy 1000" + out,
                 "not a checkpoint");
  ExpectBadInput("infer --random-weights tiny --image /etc/hostname --fx 1000 --fy 1000" + out,
                 "neither JPEG nor PNG, and FFmpeg cannot decode it");
  ExpectBadInput("infer --random-weights tiny --image " + Tmp() + "/none.png --fx 9 --fy 9" + out,
                 "cannot read image");
  ExpectBadInput("infer --random-weights tiny --image " + Tmp() + " --fx 9 --fy 9" + out,
                 "cannot read image " + Tmp() + ": Is a directory");
  ExpectBadInput("infer --random-weights tiny" + img + " --fx 0 --fy 1000" + out,
                 "focal lengths must be positive");
  ExpectBadInput("infer --random-weights tiny" + img + " --fx nan --fy 1000" + out,
                 "focal lengths must be positive");
  ExpectBadInput("infer" + ok + " --cx 3" + out, "requires --cy");
  ExpectBadInput("infer" + ok + " --out " + Tmp() + "/e.txt", "use a .pfm, .png");
  ExpectBadInput("infer" + ok + " --frame sideways" + out, "--frame");
  ExpectBadInput("infer" + ok + " --device tpu" + out, "unknown device");
  ExpectBadInput("infer" + ok + " --precision fp16" + out, "fp16 runs on CUDA only");
  ExpectBadInput("infer" + ok + " --cuda-graphs" + out, "CUDA graphs need a CUDA device");
  ExpectBadInput("infer" + ok + " --precision fp8" + out, "unknown precision 'fp8'");
  ExpectBadInput("infer --random-weights huge07" + img + " --fx 1000 --fy 1000" + out,
                 "unknown variant 'huge07'");
  ExpectBadInput("infer" + ok + " --max-frame-pixels 1000" + out, "pixel limit");
  ExpectBadInput("infer --random-weights tiny" + img + " --fx 1 --fy 1" + out,
                 "empty field-of-view window");
  // Nowhere to write is said before the network loads (here: before the missing checkpoint).
  ExpectBadInput("infer --checkpoint " + Tmp() + "/none.pth" + img +
                     " --fx 1000 --fy 1000 --out /proc/sm4depth/e.pfm",
                 "cannot write /proc/sm4depth/e.pfm: No such file or directory");
  ExpectBadInput("infer --checkpoint " + Tmp() + "/none.pth" + img + " --fx 1000 --fy 1000" +
                     out + " --json /proc/sm4depth/m.json",
                 "cannot write /proc/sm4depth/m.json");
  ExpectBadInput("infer" + ok + out + " --no-such-flag", "no-such-flag");
  ExpectBadInput("", "subcommand");
  ExpectBadInput("frobnicate --fx 1", "'frobnicate' is not a command; the commands are video, ");
  ExpectBadInput("infer" + ok + out + " --no-such-flag", "(see sm4depth infer --help)");
  ExpectBadInput("info " + Tmp() + "/none.safetensors", "cannot open");
  ExpectBadInput("convert " + dir + "/checkpoint.pth " + Tmp() + "/x.bin", "must end in .safetensors");
}

// Numeric flags say what they take and what they got (CLI11's own checks print the double
// range, "not in range 0.000000 to 1797693...", also for a value that is not a number).
TEST(CliErrors, NumericFlagsSayWhatTheyTakeAndWhatTheyGot) {
  const std::string video = "video /nonexistent.avi --random-weights tiny --fx 9 --fy 9 --out " +
                            Tmp() + "/v --frames-csv " + Tmp() + "/v/f.csv";
  ExpectBadInput(video + " --stride 0", "--stride: must be a whole number >= 1, got '0'");
  ExpectBadInput(video + " --stride 1.5", "--stride: must be a whole number >= 1, got '1.5'");
  ExpectBadInput(video + " --start -1", "--start: must be a whole number >= 0, got '-1'");
  ExpectBadInput(video + " --max-frames abc", "--max-frames: must be a whole number >= 1, got 'abc'");
  ExpectBadInput(video + " --max-batch-size 65",
                 "--max-batch-size: must be a whole number in 1..64, got '65'");
  ExpectBadInput(video + " --threads -2", "--threads: must be a whole number in 0..1024, got '-2'");
  ExpectBadInput(video + " --threads 100000",
                 "--threads: must be a whole number in 0..1024, got '100000'");
  ExpectBadInput(video + " --stabilize --blend 1", "--blend: must be a number in [0, 0.999], got '1'");
  ExpectBadInput("bench --server 127.0.0.1:1 --seconds 0",
                 "--seconds: must be a number in [0.001, 86400], got '0'");
  ExpectBadInput("bench --server 127.0.0.1:1 --fps nan", "--fps: must be a number > 0, got 'nan'");
  ExpectBadInput("video /x.avi --server 127.0.0.1:1 --connect-timeout -3 --fx 9 --fy 9",
                 "--connect-timeout: must be a number > 0, got '-3'");
  ExpectBadInput("stereo --sbs 0 --sgbm-block x",
                 "--sgbm-block: must be an odd whole number in 1..255, got 'x'");
  ExpectBadInput("stereo --sbs 0 --sgbm-block 4",
                 "--sgbm-block: must be an odd whole number in 1..255, got '4'");
  ExpectBadInput("stereo --sbs 0 --sgbm-disparities 100",
                 "--sgbm-disparities: must be 0 or a multiple of 16 up to 4096, got '100'");
  ExpectBadInput("health 127.0.0.1:1 --timeout 0", "--timeout: must be a number > 0, got '0'");
  // CLI11's own sentences, said plainly: a flag given twice, a value of the wrong type.
  ExpectBadInput(video + " --fx 10",
                 "--fx is given 2 times; give it once (see sm4depth video --help)");
  ExpectBadInput("infer --image a.png --image b.png", "--image is given 2 times; give it once");
  ExpectBadInput(video + " --cx abc --cy 3", "--cx: must be a number, got 'abc'");
  for (const char* flag : {"--stride 0", "--max-frames abc", "--threads -2"}) {
    Result r = RunCli(video + " " + flag);
    EXPECT_EQ(r.output.find("0.000000"), std::string::npos) << r.output;
    EXPECT_NE(r.output.find("(see sm4depth video --help)"), std::string::npos) << r.output;
  }
  // Whole numbers are decimal: CLI11 read "010" as octal 8 (after the range check had read
  // 10), "0x2" as 2, and a number past 64 bits as INT64_MAX.
  ExpectBadInput(video + " --max-frames 0x2", "--max-frames: must be a whole number >= 1, got '0x2'");
  ExpectBadInput(video + " --max-frames 99999999999999999999",
                 "--max-frames: must be a whole number >= 1, got '99999999999999999999'");
  ExpectBadInput(video + " --max-batch-size 065",
                 "--max-batch-size: must be a whole number in 1..64, got '65'");
  const std::string csv = Tmp() + "/decimal.csv";
  Result r = RunCli("video /usr/share/doc/opencv-doc/examples/data/vtest.avi"
                    " --random-weights tiny --fx 500 --fy 500 --max-frames 02 --stride 010 "
                    "--out " + Tmp() + "/decimal --frames-csv " + csv);
  ASSERT_EQ(r.code, 0) << r.output;
  std::ifstream in(csv);
  std::string header, first, second;
  std::getline(in, header);
  std::getline(in, first);
  std::getline(in, second);
  EXPECT_EQ(first.substr(0, 2), "0,") << first;
  EXPECT_EQ(second.substr(0, 3), "10,") << second;  // not 8
}

// No output is written over an input or over another output: the check comes before anything
// runs, and the input is left as it was. (`--frames-csv clip.avi` wrote the CSV over the video;
// `--mask depth.pfm --out depth.pfm` kept only the mask.)
TEST(CliErrors, NoOutputOverwritesAnInputOrAnotherOutput) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  const std::string d = testing::MakeTempDir("cli-distinct");
  const std::string image = d + "/frame.png";
  const std::string video = d + "/clip.avi";
  const std::string bytes = testing::ReadFileBytes(dir + "/aloe_left.png");
  testing::WriteFileBytes(image, bytes);
  testing::WriteFileBytes(video, "stands for a video");
  const std::string infer = "infer --random-weights tiny --image " + image + " --fx 900 --fy 900";
  ExpectBadInput(infer + " --out " + image,
                 "--out " + image + " is the input image (--image): writing it would destroy "
                 "the input");
  ExpectBadInput(infer + " --out " + d + "/../" + d.substr(d.rfind('/') + 1) + "/frame.png",
                 "is the input image (--image)");
  ExpectBadInput(infer + " --out " + d + "/depth.pfm --mask " + d + "/./depth.pfm",
                 "--mask " + d + "/./depth.pfm is also --out; give each output a file of its own");
  ExpectBadInput(infer + " --out " + d + "/depth.png --json " + d + "/depth.png",
                 "--json " + d + "/depth.png is also --out");
  const std::string stream = " --random-weights tiny --fx 900 --fy 900 --out " + d + "/o";
  ExpectBadInput("video " + video + stream + " --frames-csv " + video,
                 "--frames-csv " + video + " is the input video: writing it would destroy");
  ExpectBadInput("video " + video + stream + " --preview " + d + "/p.mp4 --frames-csv " + d +
                     "/p.mp4",
                 "--preview " + d + "/p.mp4 is also --frames-csv");
  ExpectBadInput("image " + image + stream + " --frames-csv " + image, "is an input image");
  ExpectBadInput("stereo --sbs " + video + " --calib " + d + "/calib.yml --out " + d +
                     "/o --frames-csv " + d + "/calib.yml",
                 "is the calibration (--calib)");
  ExpectBadInput("bench --server 127.0.0.1:1 --video " + video + " --json " + video,
                 "--json " + video + " is the input video");
  EXPECT_EQ(testing::ReadFileBytes(image), bytes);
  EXPECT_EQ(testing::ReadFileBytes(video), "stands for a video");
  // Nor in a directory the run fills with files it names itself (out/depth/000000.exr was
  // written over by the CSV, and the summary counted that depth as written), whether or not
  // the file is there yet; an input there is refused too.
  ASSERT_EQ(::mkdir((d + "/o").c_str(), 0755), 0);
  ASSERT_EQ(::mkdir((d + "/o/depth").c_str(), 0755), 0);
  testing::WriteFileBytes(d + "/o/depth/000000.exr", "an earlier run's depth");
  ExpectBadInput("video " + video + stream + " --depth-exr --frames-csv " + d +
                     "/o/depth/000000.exr",
                 "--frames-csv " + d + "/o/depth/000000.exr is in " + d + "/o/depth, where "
                 "this run writes its depth files: give it a place outside it");
  EXPECT_EQ(testing::ReadFileBytes(d + "/o/depth/000000.exr"), "an earlier run's depth");
  ExpectBadInput("video " + video + stream + " --mask --preview " + d + "/o/mask/p.mp4",
                 "--preview " + d + "/o/mask/p.mp4 is in " + d + "/o/mask, where this run "
                 "writes its masks");
  ExpectBadInput("image " + image + stream + " --pointcloud --frames-csv " + d +
                     "/o/pointcloud/f.csv",
                 "where this run writes its point clouds");
  testing::WriteFileBytes(d + "/o/depth/frame.png", bytes);
  ExpectBadInput("image " + d + "/o/depth/frame.png" + stream + " --depth-png16 mm",
                 "an input image " + d + "/o/depth/frame.png is in " + d + "/o/depth, where "
                 "this run writes its depth files");
  // stereo's comparison files are outputs too.
  ExpectBadInput("stereo --sbs " + video + " --calib " + d + "/calib.yml --out " + d +
                     "/o --reference sgbm --frames-csv " + d + "/o/metrics.csv",
                 "--frames-csv " + d + "/o/metrics.csv is also the SGBM comparison's "
                 "metrics.csv; give each output a file of its own");
  ExpectBadInput("stereo --sbs " + video + " --calib " + d + "/calib.yml --out " + d +
                     "/o --reference sgbm --frames-csv " + d + "/o/reference/f.csv",
                 "where this run writes its stereo depth files");
  // A hard link is the same file too.
  ASSERT_EQ(::link(image.c_str(), (d + "/linked.png").c_str()), 0);
  ExpectBadInput(infer + " --out " + d + "/linked.png", "is the input image");
  // Devices may be named by several outputs.
  Result r = RunCli(infer + " --out " + d + "/depth.pfm --json /dev/null --mask /dev/null");
  EXPECT_EQ(r.code, 0) << r.output;
}

// Outputs that are not regular files are written through, not replaced: a link to standard
// output prints, /dev/null stays a device, and a bench result nobody can write is said before
// the run waits for a server.
// A depth file cut short by a file size limit is a failure (exit 1, one line) and is not left
// under its name. Trap: the PFM went through OpenCV's unchecked temporary file, so under
// `ulimit -f` (or a full /tmp) a cut-short .pfm was written and the run said "wrote", exit 0;
// with no usable temporary directory no PFM could be written at all.
TEST(CliOutputs, AFileSizeLimitLeavesNoCutShortDepthFileAndPfmNeedsNoTemporaryFile) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  const std::string d = testing::MakeTempDir("cli-fsize");
  const std::string infer = "infer --checkpoint " + dir + "/checkpoint.pth --image " + dir +
                            "/aloe_left.png --fx 1000 --fy 1000 --out ";
  for (const char* name : {"big.pfm", "big.exr"}) {
    const std::string out = d + "/" + name;
    Result r;
    r.code = RunCommand("ulimit -f 1000; exec env -u SM4DEPTH_CHECKPOINT " + Cli() + " " +
                            infer + out,
                        &r.output);
    EXPECT_EQ(r.code, 1) << r.output;
    EXPECT_NE(r.output.find("sm4depth: cannot write " + out + ": File too large"),
              std::string::npos)
        << r.output;
    EXPECT_FALSE(std::ifstream(out).good()) << "a cut-short " << out << " was left";
  }
  Result r;
  r.code = RunCommand("ls -A " + d, &r.output);
  EXPECT_EQ(r.output, "") << "partial files left behind";
  // 1282 x 1110 floats and a 16-byte header, with nowhere for a temporary file.
  const std::string whole = d + "/whole.pfm";
  r.code = RunCommand("env -u SM4DEPTH_CHECKPOINT OPENCV_TEMP_PATH=/nonexistent-dir " + Cli() +
                          " " + infer + whole,
                      &r.output);
  ASSERT_EQ(r.code, 0) << r.output;
  std::ifstream in(whole, std::ios::binary | std::ios::ate);
  EXPECT_EQ(static_cast<int64_t>(in.tellg()), 16 + int64_t{1282} * 1110 * 4);
}

TEST(CliOutputs, LinksAndDevicesAreWrittenThroughNotReplaced) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  const std::string d = testing::MakeTempDir("cli-through");
  const std::string link = d + "/stdout.json";
  ASSERT_EQ(::symlink("/proc/self/fd/1", link.c_str()), 0);
  Result r = RunCli("infer --random-weights tiny --image " + dir +
                    "/aloe_left.png --fx 900 --fy 900 --out " + d + "/depth.pfm --json " + link);
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find("\"range_domain_probabilities\""), std::string::npos) << r.output;
  struct stat st;
  ASSERT_EQ(::lstat(link.c_str(), &st), 0);
  EXPECT_TRUE(S_ISLNK(st.st_mode)) << "the link was replaced by a file";
  const auto t0 = std::chrono::steady_clock::now();
  ExpectBadInput("bench --server 127.0.0.1:1 --connect-timeout 30 --json /proc/sm4depth/b.json",
                 "cannot write /proc/sm4depth/b.json");
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(20));
  ExpectBadInput("video /nonexistent.avi --random-weights tiny --fx 9 --fy 9 --out " + d +
                     "/o --frames-csv " + d,
                 "cannot write " + d + ": Is a directory");
}

TEST(CliCheckpoint, ConvertThenInfo) {
  SM4DEPTH_REQUIRE_FIXTURE(dir);
  const std::string out = Tmp() + "/converted.safetensors";
  // A file size limit (or a full disk) part-way: a failure while running, exit 1 (it was 2,
  // "bad input"), and nothing under the name.
  Result limited;
  // (As a user's shell runs it: SIGXFSZ not ignored by the caller.)
  limited.code = RunCommand("ulimit -f 100; exec env -u SM4DEPTH_CHECKPOINT " +
                                Cli() + " convert " + dir + "/checkpoint.pth " + out,
                            &limited.output);
  EXPECT_EQ(limited.code, 1) << limited.output;
  EXPECT_EQ(limited.output, "sm4depth: cannot write " + out + ": File too large\n");
  EXPECT_FALSE(std::ifstream(out).good());
  Result r = RunCli("convert " + dir + "/checkpoint.pth " + out);
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find("tiny, 451 tensors"), std::string::npos) << r.output;
  r = RunCli("info " + out + " --json");
  ASSERT_EQ(r.code, 0) << r.output;
  const auto info = nlohmann::json::parse(r.output, nullptr, false);
  ASSERT_FALSE(info.is_discarded()) << r.output;
  EXPECT_EQ(info.at("variant").get<std::string>(), "tiny");
  EXPECT_EQ(info.at("format").get<std::string>(), "safetensors");
  EXPECT_EQ(info.at("parameters").get<int64_t>(), 1585558);
  EXPECT_EQ(info.at("range_domains").get<int64_t>(), 4);
  EXPECT_EQ(info.at("bins").get<int64_t>(), 64);
  // The training step is kept, and shown for the safetensors file too (it was for the .pth
  // only), also after a second conversion (which dropped it).
  EXPECT_EQ(info.value("global_step", int64_t{0}), 123456) << r.output;
  const std::string again = Tmp() + "/converted-again.safetensors";
  ASSERT_EQ(RunCli("convert " + out + " " + again).code, 0);
  r = RunCli("info " + again);
  ASSERT_EQ(r.code, 0) << r.output;
  EXPECT_NE(r.output.find("global step: 123456"), std::string::npos) << r.output;
  r = RunCli("info " + dir + "/checkpoint.pth");
  ASSERT_EQ(r.code, 0);
  EXPECT_NE(r.output.find("format: torch-zip"), std::string::npos) << r.output;
  EXPECT_NE(r.output.find("global step: 123456"), std::string::npos) << r.output;
  // The converted file gives the same depth.
  r = RunCli("infer --checkpoint " + out + " --image " + dir +
          "/aloe_left.png --fx 1000 --fy 1000 --frame aligned --out " + Tmp() + "/conv.pfm");
  ASSERT_EQ(r.code, 0) << r.output;
  auto depth = ReadDepthFile(Tmp() + "/conv.pfm");
  auto e = testing::CompareRelative(*depth, testing::ReadFloats(dir + "/depth.f32"));
  EXPECT_LE(e.mean, 1e-5);
}

TEST(CliHelp, HelpDocumentsEveryInferFlagAndExitsZero) {
  Result r = RunCli("infer --help");
  EXPECT_EQ(r.code, 0);
  for (const char* flag : {"--checkpoint", "--random-weights", "--image", "--fx", "--fy", "--cx",
                           "--cy", "--frame", "--flip-tta", "--device", "--out", "--json",
                           "--colorize"}) {
    EXPECT_NE(r.output.find(flag), std::string::npos) << flag;
  }
}

}  // namespace
}  // namespace sm4depth
