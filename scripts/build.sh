#!/usr/bin/env bash
# Configures and builds sm4depth (Release, Ninja, ccache) into ./build.
set -euo pipefail
cd "$(dirname "$0")/.."
export CCACHE_DIR="${CCACHE_DIR:-$HOME/.ccache}"
cmake -S . -B build -G Ninja -DCMAKE_BUILD_TYPE=Release "$@" >/dev/null
# Two cores and LibTorch headers: more parallel jobs only add memory pressure.
cmake --build build --parallel "${SM4DEPTH_BUILD_JOBS:-2}"
