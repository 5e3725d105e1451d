// sm4depth: the command-line tool. The streaming subcommands (video, stereo, image) run the
// network in process by default or go through sm4depth-server with --server; infer, convert
// and info work on one image or one checkpoint.
#include <CLI/CLI.hpp>

#include <csignal>
#include <cstdlib>
#include <filesystem>

#include <functional>
#include <iostream>
#include <map>
#include <string>

#include <opencv2/core/utils/logger.hpp>

#include "absl/strings/str_cat.h"

#include "bench_command.h"
#include "exit_codes.h"
#include "flag_checks.h"
#include "health_command.h"
#include "offline_commands.h"
#include "stream_commands.h"
#include "sm4depth/client.h"
#include "sm4depth/depth_model.h"

int main(int argc, char** argv) {
  // Before any thread starts: the network's heap settings (one arena; see depth_model.h) for
  // glibc's malloc. With jemalloc (process_allocator.h) its malloc_conf does the same.
  sm4depth::RetainFreedMemory();
  // A file size limit (`ulimit -f`, a service's LimitFSIZE) is a write that fails with EFBIG,
  // reported as a full disk is (exit 1, one line, nothing cut short left under its name).
  // TRAP: the signal's default killed the command at the limit: exit 153, no line of its own,
  // and the .partial files of its atomic writes left behind.
  std::signal(SIGXFSZ, SIG_IGN);
  // OpenCV's own warnings (camera probing, GStreamer, FileStorage) would break the one-line
  // errors; every failure is reported here. OPENCV_LOG_LEVEL still applies when set.
  if (std::getenv("OPENCV_LOG_LEVEL") == nullptr) {
    cv::utils::logging::setLogLevel(cv::utils::logging::LOG_LEVEL_SILENT);
  }
  // So would FFmpeg's, which OpenCV's FFmpeg backend lets through at error level ("[msmpeg4 @
  // 0x...] Error at MB: 1004" from a damaged video); a video that ends early is said once, by
  // the command (FrameSource::EndedEarly). OpenCV reads this variable when it first opens a
  // video: -8 is AV_LOG_QUIET. OPENCV_FFMPEG_LOGLEVEL given by the user still applies.
  ::setenv("OPENCV_FFMPEG_LOGLEVEL", "-8", /*overwrite=*/0);
  // gRPC's own log lines would too: the command's error says why a server was not reached.
  // GRPC_VERBOSITY still brings them back.
  sm4depth::DropGrpcLogLinesUnlessAsked();
  CLI::App app{"sm4depth: monocular metric depth (SM4Depth) from images with intrinsics"};
  app.require_subcommand(1);
  app.set_version_flag("--version", "sm4depth 0.1.0");
  std::map<CLI::App*, std::function<int()>> runners;
  auto add = [&](std::function<int()> (*adder)(CLI::App&)) {
    auto run = adder(app);
    runners[app.get_subcommands({}).back()] = std::move(run);
  };
  add(sm4depth::cli::AddVideoCommand);
  add(sm4depth::cli::AddStereoCommand);
  add(sm4depth::cli::AddImageCommand);
  add(sm4depth::cli::AddInferCommand);
  add(sm4depth::cli::AddConvertCommand);
  add(sm4depth::cli::AddInfoCommand);
  add(sm4depth::cli::AddBenchCommand);
  add(sm4depth::cli::AddHealthCommand);
  // An unknown first word would otherwise get CLI11's "A subcommand is required".
  if (argc > 1 && argv[1][0] != '-') {
    std::string known;
    bool found = false;
    for (const CLI::App* sub : app.get_subcommands({})) {
      found = found || sub->check_name(argv[1]);
      known += (known.empty() ? "" : ", ") + sub->get_name();
    }
    if (!found) {
      std::cerr << "sm4depth: '" << argv[1] << "' is not a command; the commands are " << known
                << " (see sm4depth --help)\n";
      return sm4depth::cli::kExitBadInput;
    }
  }
  sm4depth::cli::DecimalIntegers(app);
  try {
    app.parse(argc, argv);
  } catch (const CLI::CallForHelp&) {
    std::cout << app.help();
    return sm4depth::cli::kExitOk;
  } catch (const CLI::CallForAllHelp&) {
    std::cout << app.help("", CLI::AppFormatMode::All);
    return sm4depth::cli::kExitOk;
  } catch (const CLI::CallForVersion&) {
    std::cout << app.version() << "\n";
    return sm4depth::cli::kExitOk;
  } catch (const CLI::ParseError& e) {
    // Point at the help of the command whose flags were wrong.
    std::string help = "sm4depth";
    for (const CLI::App* sub : app.get_subcommands()) help += " " + sub->get_name();
    // A file whose name starts with '-' is read as a flag: `image -dash.png` said only "IMG is
    // required". Named, where such a file exists.
    std::string dashed;
    for (int i = 2; i < argc && dashed.empty(); ++i) {
      std::error_code ec;
      const std::string arg = argv[i];
      if (arg.size() > 1 && arg[0] == '-' && arg != "--" && std::filesystem::exists(arg, ec)) {
        dashed = absl::StrCat("; ", arg, " was taken for a flag: give it as ./", arg);
      }
    }
    std::cerr << "sm4depth: " << sm4depth::cli::FlagErrorMessage(app, e) << dashed << " (see "
              << help << " --help)\n";
    return sm4depth::cli::kExitBadInput;
  }
  for (CLI::App* sub : app.get_subcommands()) {
    auto it = runners.find(sub);
    if (it != runners.end()) return it->second();
  }
  return sm4depth::cli::kExitBadInput;
}
