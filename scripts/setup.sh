#!/usr/bin/env bash
# Set-up on a fresh Debian 12 machine: installs the dependencies, builds, and runs the main job
# (`sm4depth infer`) on a real sample, the Middlebury "aloe" frame from Debian's opencv-doc.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/build.sh

sample=/usr/share/doc/opencv-doc/examples/data/aloeL.jpg
checkpoint="${SM4DEPTH_CHECKPOINT:-models/best_ckpt}"
mkdir -p out
if [ -f "$checkpoint" ]; then
  weights=(--checkpoint "$checkpoint")
else
  echo "setup: no checkpoint at $checkpoint (download the authors' best_ckpt, see README);" \
       "running the same path with --random-weights base07, an untrained network"
  weights=(--random-weights base07)
fi
# Middlebury 2006 full-size frames: focal length 3740 px, principal point at the centre.
build/bin/sm4depth infer "${weights[@]}" --image "$sample" --fx 3740 --fy 3740 \
  --out out/aloeL_depth.pfm --json out/aloeL_depth.json --colorize out/aloeL_depth_preview.png
echo "setup: done; depth in out/aloeL_depth.pfm, metadata in out/aloeL_depth.json"
