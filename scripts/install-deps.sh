#!/usr/bin/env bash
# Installs every build and runtime dependency of sm4depth from Debian 12 packages.
set -euo pipefail
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO=sudo; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq >/dev/null
# libopenblas0-openmp: without it Debian's libtorch runs matrix products on the reference BLAS
# (about 3 GFLOP/s here) and one base07 frame takes tens of seconds instead of about two.
$SUDO apt-get install -y -qq --no-install-recommends >/dev/null \
  build-essential cmake ninja-build ccache pkg-config git ca-certificates \
  libtorch-dev libopenblas0-openmp \
  libopencv-dev \
  libgrpc++-dev libprotobuf-dev protobuf-compiler protobuf-compiler-grpc \
  libabsl-dev libspdlog-dev libfmt-dev libcli11-dev \
  libgtest-dev libgmock-dev libbenchmark-dev \
  frei0r-plugins-dev ffmpeg melt \
  opencv-doc
