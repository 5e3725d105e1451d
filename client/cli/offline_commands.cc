#include "offline_commands.h"

#include <sys/stat.h>

#include <algorithm>
#include <cmath>
#include <chrono>
#include <cstdlib>
#include <fstream>
#include <iostream>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "depth_outputs.h"
#include "exit_codes.h"
#include "flag_checks.h"
#include "frame_source.h"
#include "json_output.h"
#include "weights_flags.h"
#include "sm4depth/atomic_file.h"
#include "sm4depth/checkpoint.h"
#include "sm4depth/depth_encoding.h"
#include "sm4depth/depth_model.h"
#include "sm4depth/fov_alignment.h"
#include "sm4depth/image_decode.h"
#include "sm4depth/point_cloud.h"

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace sm4depth::cli {
namespace {

double SecondsSince(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

Json RectJson(const PixelRect& r) { return Json::array({r.x, r.y, r.width, r.height}); }

// Min, median and max over valid (> 0, finite) pixels: values of the float map, written as
// floats.
Json DepthStats(const cv::Mat& depth) {
  const DepthSummary d = SummarizeDepth(depth);
  Json s = {{"valid_pixels", d.valid_pixels}};
  if (d.valid_pixels == 0) return s;
  s["median_m"] = FloatForJson(static_cast<float>(d.median_m));
  s["min_m"] = FloatForJson(static_cast<float>(d.min_m));
  s["max_m"] = FloatForJson(static_cast<float>(d.max_m));
  return s;
}

absl::Status WriteText(const std::string& path, const std::string& text) {
  return WriteFileAtomically(path, text);
}

struct InferFlags {
  WeightsFlags weights;
  std::string image;
  double fx = 0, fy = 0;
  std::optional<double> cx, cy;
  std::string frame = "original";
  bool flip_tta = false;
  std::string out;
  std::string json;
  std::string colorize;
  std::string colorize_range = "0.5:80";
  std::string mask;
  std::string pointcloud;
  int64_t max_frame_pixels = kDefaultMaxFramePixels;
};

int RunInfer(const InferFlags& f) {
  const auto t_start = std::chrono::steady_clock::now();
  if (!IsDepthFileExtension(f.out)) {
    return Fail(absl::InvalidArgumentError(
        absl::StrCat("--out ", f.out, ": use a .pfm, .png (16-bit, depth x 256) or .exr file")));
  }
  if (!f.pointcloud.empty() && !absl::EndsWith(f.pointcloud, ".ply")) {
    return Fail(absl::InvalidArgumentError(
        absl::StrCat("--pointcloud ", f.pointcloud, ": use a .ply file")));
  }
  auto range = ParseDepthRange(f.colorize_range);
  if (!range.ok()) return Fail(range.status());
  if (absl::Status st = DistinctFiles({{"--out", f.out},
                                       {"--json", f.json},
                                       {"--colorize", f.colorize},
                                       {"--mask", f.mask},
                                       {"--pointcloud", f.pointcloud}},
                                      {{"the input image (--image)", f.image},
                                       {"the checkpoint", f.weights.checkpoint}});
      !st.ok()) {
    return Fail(st);
  }
  Intrinsics k(f.fx, f.fy);
  k.cx = f.cx;
  k.cy = f.cy;
  if (absl::Status st = ValidateIntrinsics(k); !st.ok()) return Fail(st);
  // Every file asked for can be written, before the network loads and runs.
  for (const std::string* path : {&f.out, &f.json, &f.colorize, &f.mask, &f.pointcloud}) {
    if (path->empty()) continue;
    if (absl::Status st = CheckWritable(*path); !st.ok()) return Fail(st);
  }

  auto t0 = std::chrono::steady_clock::now();
  auto image = ReadStill(f.image, f.max_frame_pixels);
  if (!image.ok()) return Fail(image.status());
  if (std::string w = ExifOrientationWarning(f.image); !w.empty()) {
    std::cerr << "sm4depth: warning: " << w << "\n";
  }
  const double decode_s = SecondsSince(t0);

  t0 = std::chrono::steady_clock::now();
  auto alignment = ComputeFovAlignment(image->cols, image->rows, k, f.max_frame_pixels);
  if (!alignment.ok()) return Fail(alignment.status());
  auto aligned = AlignImage(*image, PixelOrder::kBgr, *alignment);
  if (!aligned.ok()) return Fail(aligned.status());
  const double align_s = SecondsSince(t0);

  t0 = std::chrono::steady_clock::now();
  auto model = f.weights.Build();
  if (!model.ok()) return Fail(model.status());
  const double load_s = SecondsSince(t0);

  PredictOptions options;
  options.flip_tta = f.flip_tta;
  t0 = std::chrono::steady_clock::now();
  auto prediction = (*model)->Predict({*aligned}, {options});
  if (!prediction.ok()) return Fail(prediction.status());
  const double network_s = SecondsSince(t0);
  const DepthPrediction& p = (*prediction)[0];

  t0 = std::chrono::steady_clock::now();
  const bool original = f.frame == "original";
  cv::Mat depth = original ? MapToOriginal(p.depth, *alignment) : p.depth;
  if (absl::Status st = WriteDepthFile(f.out, depth); !st.ok()) return Fail(st);
  if (!f.colorize.empty()) {
    cv::Mat preview = ColorizeDepth(depth, range->first, range->second);
    auto bytes = std::vector<uchar>();
    if (!cv::imencode(".png", preview, bytes)) {
      return Fail(absl::InternalError("PNG encoding of the preview failed"));
    }
    if (absl::Status st = WriteText(f.colorize, std::string(bytes.begin(), bytes.end()));
        !st.ok()) {
      return Fail(st);
    }
  }
  if (!f.mask.empty()) {
    cv::Mat mask = original ? ValidityMask(*alignment) : AlignedValidityMask(*alignment);
    std::vector<uchar> bytes;
    if (!cv::imencode(".png", mask, bytes)) {
      return Fail(absl::InternalError("PNG encoding of the mask failed"));
    }
    if (absl::Status st = WriteText(f.mask, std::string(bytes.begin(), bytes.end())); !st.ok()) {
      return Fail(st);
    }
  }
  int64_t points = 0;
  if (!f.pointcloud.empty()) {
    // Coloured from the pixels the depth map stands on: the image, or the aligned frame.
    cv::Mat color = *image;
    if (!original) {
      cv::Mat rgb8;
      aligned->convertTo(rgb8, CV_8UC3, 255.0);
      cv::cvtColor(rgb8, color, cv::COLOR_RGB2BGR);
    }
    const PinholeIntrinsics grid =
        original ? ImageIntrinsics(*alignment, k) : AlignedFrameIntrinsics(*alignment, k);
    auto n = WritePointCloudPly(f.pointcloud, depth, color, grid);
    if (!n.ok()) return Fail(n.status());
    points = *n;
  }
  const double post_s = SecondsSince(t0);

  const ModelInfo& info = (*model)->info();
  if (!f.json.empty()) {
    Json meta;
    meta["image"] = f.image;
    meta["image_size"] = Json::array({image->cols, image->rows});
    Json intr;
    intr["fx"] = f.fx;
    intr["fy"] = f.fy;
    intr["cx"] = k.cx ? *k.cx : image->cols / 2.0;
    intr["cy"] = k.cy ? *k.cy : image->rows / 2.0;
    meta["intrinsics"] = std::move(intr);
    meta["output"] = f.out;
    meta["frame"] = f.frame;
    meta["output_size"] = Json::array({depth.cols, depth.rows});
    meta["flip_tta"] = f.flip_tta;
    Json m;
    m["variant"] = info.variant;
    m["source"] = info.source;
    m["format"] = info.format;
    m["random_weights"] = info.random_weights;
    m["parameters"] = info.parameters;
    m["device"] = info.device;
    m["precision"] = PrecisionName(info.precision);
    m["threads"] = info.threads;
    meta["model"] = std::move(m);
    Json a;
    a["source_rect"] = RectJson(alignment->source);
    a["valid_rect"] = RectJson(alignment->valid_region());
    a["aligned_size"] = Json::array({alignment->aligned_width, alignment->aligned_height});
    a["scale"] = Json::array({alignment->scale_x(), alignment->scale_y()});
    a["aligned_fx"] = alignment->aligned_fx(f.fx);
    a["aligned_fy"] = alignment->aligned_fy(f.fy);
    a["padded"] = alignment->needs_padding();
    meta["alignment"] = std::move(a);
    meta["range_domain_probabilities"] = FloatsForJson(p.range_domain_probabilities);
    meta["range_domain_upper_bounds_m"] = info.range_domain_upper_bounds_m;
    meta["bin_centers_m"] = FloatsForJson(p.bin_centers);
    meta["depth"] = DepthStats(depth);
    if (!f.pointcloud.empty()) meta["pointcloud_points"] = points;
    Json t;
    t["decode"] = decode_s * 1e3;
    t["align"] = align_s * 1e3;
    t["model_load"] = load_s * 1e3;
    t["network"] = network_s * 1e3;
    t["postprocess"] = post_s * 1e3;
    t["total"] = SecondsSince(t_start) * 1e3;
    meta["timings_ms"] = std::move(t);
    if (absl::Status st = WriteText(f.json, DumpJson(meta)); !st.ok()) return Fail(st);
  }
  std::vector<std::string> domains;
  for (size_t i = 0; i < p.range_domain_probabilities.size(); ++i) {
    domains.push_back(absl::StrFormat("<=%.0fm %.2f", info.range_domain_upper_bounds_m[i],
                                      p.range_domain_probabilities[i]));
  }
  // On stderr: stdout may be the data (--json /dev/stdout, which this line made invalid JSON).
  std::cerr << absl::StrFormat(
      "wrote %s: %dx%d %s frame, %s network%s, %.2f s (network %.2f s); range domains: %s\n",
      f.out, depth.cols, depth.rows, f.frame, info.variant,
      info.random_weights ? " (RANDOM WEIGHTS)" : "", SecondsSince(t_start), network_s,
      absl::StrJoin(domains, ", "));
  return kExitOk;
}

}  // namespace

std::function<int()> AddInferCommand(CLI::App& app) {
  auto flags = std::make_shared<InferFlags>();
  CLI::App* cmd = app.add_subcommand(
      "infer", "run the network on one image, offline (no server), and write its depth map");
  flags->weights.Add(cmd);
  cmd->add_option("--image", flags->image,
                  "input image: JPEG, PNG, or another format FFmpeg reads (WebP, TIFF, BMP, ...)")
      ->required();
  cmd->add_option("--fx", flags->fx, "focal length in pixels of the image")->required();
  cmd->add_option("--fy", flags->fy, "focal length in pixels of the image")->required();
  auto* cx = cmd->add_option("--cx", flags->cx, "principal point x in pixels (default: centre)");
  auto* cy = cmd->add_option("--cy", flags->cy, "principal point y in pixels (default: centre)");
  cx->needs(cy);
  cy->needs(cx);
  cmd->add_option("--frame", flags->frame,
                  "original: depth on the image's pixel grid, 0 outside the aligned field of "
                  "view; aligned: the network's 564x424 frame")
      ->check(CLI::IsMember({"aligned", "original"}))
      ->capture_default_str();
  cmd->add_flag("--flip-tta", flags->flip_tta, "average with the mirrored image (authors' TTA)");
  cmd->add_option("--out", flags->out,
                  "depth file: .pfm (float32 m), .png (16-bit, m x 256), .exr (float32 m)")
      ->required();
  cmd->add_option("--json", flags->json,
                  "also write range-domain probabilities, bin centres, alignment and timings "
                  "(- for standard output)")
      ->transform(DashIsStdout());
  cmd->add_option("--colorize", flags->colorize, "also write a colour-mapped preview PNG");
  cmd->add_option("--mask", flags->mask,
                  "also write the validity mask as PNG (255 where depth comes from the image)");
  cmd->add_option("--pointcloud", flags->pointcloud,
                  "also write a coloured point cloud (binary PLY, metres, camera frame; invalid "
                  "pixels left out)");
  cmd->add_option("--colorize-range", flags->colorize_range,
                  "MIN:MAX metres of the preview's colour scale (fixed, not per image)")
      ->capture_default_str();
  cmd->add_option("--max-frame-pixels", flags->max_frame_pixels,
                  "refuse images (and field-of-view windows) with more pixels")
      ->check(WholeNumber(1))
      ->capture_default_str();
  return [flags] { return RunInfer(*flags); };
}

std::function<int()> AddConvertCommand(CLI::App& app) {
  auto in = std::make_shared<std::string>();
  auto out = std::make_shared<std::string>();
  CLI::App* cmd = app.add_subcommand(
      "convert", "convert a checkpoint (torch.save zip) to safetensors, checking it loads");
  cmd->add_option("IN", *in, "checkpoint to read")->required();
  cmd->add_option("OUT", *out, "safetensors file to write (.safetensors)")->required();
  return [in, out] {
    if (out->size() < 12 || out->substr(out->size() - 12) != ".safetensors") {
      return Fail(absl::InvalidArgumentError(
          absl::StrCat("OUT ", *out, " must end in .safetensors")));
    }
    auto t0 = std::chrono::steady_clock::now();
    if (absl::Status st = ConvertCheckpointToSafetensors(*in, *out); !st.ok()) return Fail(st);
    auto summary = InspectCheckpoint(*out);
    if (!summary.ok()) return Fail(summary.status());
    std::cout << absl::StrFormat("wrote %s: %s, %d tensors, %.1f M parameters, in %.1f s\n", *out,
                                 summary->variant, summary->tensors, summary->parameters / 1e6,
                                 SecondsSince(t0));
    return kExitOk;
  };
}

std::function<int()> AddInfoCommand(CLI::App& app) {
  auto path = std::make_shared<std::string>();
  auto json = std::make_shared<bool>(false);
  CLI::App* cmd = app.add_subcommand("info", "describe a checkpoint: variant, sizes, format");
  cmd->add_option("CHECKPOINT", *path, "checkpoint file")->required();
  cmd->add_flag("--json", *json, "print JSON instead of text");
  return [path, json] {
    auto s = InspectCheckpoint(*path);
    if (!s.ok()) return Fail(s.status());
    const NetworkConfig& c = s->config;
    Json j;
    j["path"] = s->path;
    j["format"] = WeightsFormatName(s->format);
    j["variant"] = s->variant;
    j["parameters"] = s->parameters;
    j["tensors"] = s->tensors;
    j["bytes"] = s->bytes;
    j["range_domains"] = c.range_domains;
    j["bins"] = c.bins;
    j["input_size"] = Json::array({kAlignedWidth, kAlignedHeight});
    j["embed_dim"] = c.embed_dim;
    j["depths"] = Json::array({c.depths[0], c.depths[1], c.depths[2], c.depths[3]});
    j["heads"] = Json::array({c.heads[0], c.heads[1], c.heads[2], c.heads[3]});
    j["window"] = c.window;
    j["range_domain_upper_bounds_m"] = RangeDomainUpperBounds(c.range_domains);
    if (s->global_step) j["global_step"] = *s->global_step;
    j["module_prefix"] = s->stripped_module_prefix;
    if (*json) {
      std::cout << DumpJson(j);
      return kExitOk;
    }
    std::cout << absl::StrFormat(
        "%s\n  format: %s\n  variant: %s (%s)\n  parameters: %d (%.1f M) in %d tensors\n"
        "  range domains K: %d (upper bounds %s m)\n  bins N: %d\n  input size: %dx%d\n",
        s->path, WeightsFormatName(s->format), s->variant, c.DebugString(), s->parameters,
        s->parameters / 1e6, s->tensors, c.range_domains,
        absl::StrJoin(RangeDomainUpperBounds(c.range_domains), ", "), c.bins, kAlignedWidth,
        kAlignedHeight);
    if (s->global_step) std::cout << "  global step: " << *s->global_step << "\n";
    return kExitOk;
  };
}

}  // namespace sm4depth::cli
