#!/usr/bin/env bash
# Set-up on a fresh Debian 12 machine: installs the dependencies, builds, and runs the main job,
# `sm4depth video` on 24 frames of vtest.avi from Debian's opencv-doc, in process.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/build.sh

sample=/usr/share/doc/opencv-doc/examples/data/vtest.avi
checkpoint="${SM4DEPTH_CHECKPOINT:-models/best_ckpt}"
if [ -f "$checkpoint" ]; then
  weights=(--checkpoint "$checkpoint")
else
  echo "setup: no checkpoint at $checkpoint (download the authors' best_ckpt, see README);" \
       "running the same path with --random-weights base07, an untrained network"
  weights=(--random-weights base07)
fi
# vtest.avi (768 x 576) comes without a calibration; fx = fy = 700 px is a plausible ~58 degree
# horizontal field of view for it.
rm -rf out/vtest
build/bin/sm4depth video "$sample" "${weights[@]}" --fx 700 --fy 700 --max-frames 24 \
  --out out/vtest --depth-png16 mm --preview out/vtest/preview.mp4 \
  --frames-csv out/vtest/frames.csv
echo "setup: done; depth in out/vtest/depth/, preview out/vtest/preview.mp4," \
     "per-frame CSV out/vtest/frames.csv"
