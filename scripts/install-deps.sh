#!/usr/bin/env bash
# Installs every build and runtime dependency of sm4depth from Debian 12 packages.
#   bash scripts/install-deps.sh             everything: build, tests, benchmarks, samples
#   SM4DEPTH_DEPS=build bash ...             only what building sm4depth and sm4depth-server
#                                            needs (the container image's build stage)
#   SM4DEPTH_TORCH=none                      without Debian's LibTorch (a CUDA LibTorch is
#                                            given with Torch_DIR instead)
set -euo pipefail
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO=sudo; fi
export DEBIAN_FRONTEND=noninteractive
deps="${SM4DEPTH_DEPS:-all}"
case "$deps" in all|build) ;; *) echo "install-deps: SM4DEPTH_DEPS is all or build, not '$deps'" >&2; exit 2;; esac
# libopenblas0-openmp: without it Debian's libtorch runs matrix products on the reference BLAS
# (about 3 GFLOP/s here) and one base07 frame takes tens of seconds instead of about two.
# libdnnl-dev: the oneDNN Debian's LibTorch runs on, called directly for the bf16 linears
# (core/onednn_linear.h); not with a CUDA LibTorch, which bundles its own.
torch="libtorch-dev libopenblas0-openmp libdnnl-dev"
if [ "${SM4DEPTH_TORCH:-debian}" = none ]; then torch=""; fi
packages="build-essential cmake ninja-build ccache pkg-config ca-certificates
  $torch libopencv-dev libavformat-dev
  libgrpc++-dev libprotobuf-dev protobuf-compiler protobuf-compiler-grpc libssl-dev
  libabsl-dev libspdlog-dev libfmt-dev libcli11-dev libmicrohttpd-dev frei0r-plugins-dev
  nlohmann-json3-dev libopenexr-dev libjemalloc-dev libsleef-dev zlib1g-dev"
if [ "$deps" = all ]; then
  packages="$packages git libgtest-dev libgmock-dev libbenchmark-dev ffmpeg melt opencv-doc"
  # The fuzzers (scripts/fuzz.sh): clang with libFuzzer and the sanitizer runtimes; llvm-14
  # for llvm-symbolizer (symbolised reports).
  packages="$packages clang-14 libclang-rt-14-dev llvm-14"
  # The deployment tests: docker-compose checks deploy/compose.yaml; Node.js and npm run the
  # Kubernetes schema validation (deploy/test-manifests.sh). Debian's nodejs/npm only where no
  # Node.js is installed (another one, e.g. NodeSource's, bundles its own npm and conflicts).
  packages="$packages docker-compose"
  if ! command -v npm >/dev/null 2>&1; then packages="$packages nodejs npm"; fi
fi
$SUDO apt-get update -qq >/dev/null
# shellcheck disable=SC2086
$SUDO apt-get install -y -qq --no-install-recommends >/dev/null $packages
