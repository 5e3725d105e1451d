#include "weights_flags.h"

#include <sys/stat.h>

#include <cstdlib>
#include <iostream>

#include "absl/strings/str_cat.h"
#include "flag_checks.h"

namespace sm4depth::cli {
namespace {

constexpr char kDefaultCheckpoint[] = "models/best_ckpt";
constexpr char kCheckpointHelp[] =
    "the authors' best_ckpt from github.com/1hao-Liu/SM4Depth (Google Drive or Baidu Netdisk, "
    "see README)";

bool FileExists(const std::string& path) {
  struct stat st;
  return ::stat(path.c_str(), &st) == 0;
}

}  // namespace

std::vector<CLI::Option*> WeightsFlags::Add(CLI::App* cmd) {
  std::vector<CLI::Option*> added;
  auto* ckpt = cmd->add_option(
      "--checkpoint", checkpoint,
      absl::StrCat("checkpoint (torch.save zip or safetensors); default $SM4DEPTH_CHECKPOINT or ",
                   kDefaultCheckpoint));
  added.push_back(ckpt);
  added.push_back(cmd->add_option("--random-weights", random_weights,
                                  "VARIANT[:SEED]: an explicitly labelled, randomly initialised "
                                  "network (base07, large07, tiny) instead of a checkpoint")
                      ->excludes(ckpt));
  added.push_back(
      cmd->add_option("--device", device, "cpu, cuda or cuda:N")->capture_default_str());
  added.push_back(cmd->add_option("--precision", precision,
                                  "fp32; bf16 (CPUs with AVX512-BF16 or AMX, and CUDA); fp16 (CUDA)")
                      ->capture_default_str());
  added.push_back(cmd->add_flag(
      "--cuda-graphs", cuda_graphs,
      "CUDA: capture each batch size's forward as a CUDA graph and replay it"));
  added.push_back(cmd->add_option("--threads", threads, "intra-op threads (0: one per core)")
                      ->check(WholeNumber(0, kMaxThreads))
                      ->capture_default_str());
  return added;
}

absl::StatusOr<std::unique_ptr<DepthModel>> WeightsFlags::Build() const {
  ModelOptions options;
  options.device = device;
  options.threads = threads;
  options.cuda_graphs = cuda_graphs;
  auto p = ParsePrecision(precision);
  if (!p.ok()) return p.status();
  options.precision = *p;
  if (!random_weights.empty()) {
    auto model = DepthModel::CreateRandom(random_weights, options);
    if (model.ok()) {
      std::cerr << "sm4depth: WARNING: randomly initialised network (--random-weights "
                << random_weights << "): the depth values are meaningless\n";
    }
    return model;
  }
  std::string path = checkpoint;
  if (path.empty()) {
    const char* env = std::getenv("SM4DEPTH_CHECKPOINT");
    path = env && *env ? env : kDefaultCheckpoint;
    if (!FileExists(path)) {
      return absl::NotFoundError(absl::StrCat(
          "no checkpoint at ", path, ": put ", kCheckpointHelp,
          " there, pass --checkpoint or set SM4DEPTH_CHECKPOINT, or run an untrained network "
          "with --random-weights base07"));
    }
  }
  return DepthModel::Load(path, options);
}

}  // namespace sm4depth::cli
