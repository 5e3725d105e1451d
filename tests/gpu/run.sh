#!/usr/bin/env bash
# The device check, in one go, for a machine with an NVIDIA GPU (never part of CI):
#   Torch_DIR=/opt/libtorch/share/cmake/Torch bash tests/gpu/run.sh [OUT_DIR]
# Torch_DIR names a CUDA build of LibTorch (Debian's has no CUDA); the machine also needs the
# packages scripts/install-deps.sh installs (gRPC, OpenCV, Abseil, GoogleTest, Google Benchmark).
# It builds into build-gpu/, then:
#   1. fp32 parity on the device (parity_test with SM4DEPTH_TEST_DEVICE=cuda): the fixture's
#      reference outputs within the CPU's tolerances (TF32 is off for fp32);
#   2. fp16 and bf16 against fp32 on the device (precision_test): mean relative difference
#      <= 1 %, delta1 agreement >= 0.99, on the fixture and three vtest.avi frames;
#   3. CUDA graphs (network_test's CudaGraphs and ModelOptionsErrors): one graph per batch size
#      at warm-up, replays equal to the eager forward, flip-TTA and stabilised frames;
#   4. the base07 forward at batch 1, 4, 8 and 16 in fp32, fp16 and bf16, eager and with CUDA
#      graphs (bench_forward),
# and writes OUT_DIR/gpu.json: the device, the test results and seconds per frame for each case.
# Each step's log is in OUT_DIR too. Exit status: non-zero when a test failed.
set -uo pipefail
cd "$(dirname "$0")/../.."
out="${1:-${OUT:-gpu-out}}"
mkdir -p "$out"
: "${Torch_DIR:?set Torch_DIR to a CUDA LibTorch (.../share/cmake/Torch)}"
export CCACHE_DIR="${CCACHE_DIR:-$HOME/.ccache}"

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$out/device.txt" 2>&1 ||
  echo "nvidia-smi unavailable" > "$out/device.txt"
cmake -S . -B build-gpu -G Ninja -DCMAKE_BUILD_TYPE=Release -DTorch_DIR="$Torch_DIR" \
  > "$out/configure.log" 2>&1 || { echo "configure failed: $out/configure.log"; exit 1; }
cmake --build build-gpu --target parity_test precision_test network_test bench_forward \
  --parallel "${SM4DEPTH_BUILD_JOBS:-8}" > "$out/build.log" 2>&1 ||
  { echo "build failed: $out/build.log"; exit 1; }

status=0
export SM4DEPTH_TEST_DEVICE="${SM4DEPTH_TEST_DEVICE:-cuda}"
build-gpu/bin/parity_test --gtest_output="json:$out/parity.json" > "$out/parity.log" 2>&1 || status=1
build-gpu/bin/precision_test --gtest_output="json:$out/precision.json" > "$out/precision.log" 2>&1 ||
  status=1
build-gpu/bin/network_test --gtest_filter='CudaGraphs.*:ModelOptionsErrors.*' \
  --gtest_output="json:$out/graphs.json" > "$out/graphs.log" 2>&1 || status=1
SM4DEPTH_BENCH_DEVICE="$SM4DEPTH_TEST_DEVICE" SM4DEPTH_BENCH_BATCHES=1,4,8,16 \
  SM4DEPTH_BENCH_CUDA_GRAPHS=eager,graphs \
  SM4DEPTH_BENCH_PRECISIONS=fp32,fp16,bf16 build-gpu/bin/bench_forward \
  --benchmark_repetitions=5 --benchmark_report_aggregates_only=true \
  --benchmark_out="$out/bench.json" --benchmark_out_format=json > "$out/bench.log" 2>&1 || status=1

# One JSON of figures: median/min/max seconds per frame by case, and the tests' verdicts.
python3 - "$out" <<'PY' || status=1
import json, sys, os
out = sys.argv[1]
def load(name):
    try:
        with open(os.path.join(out, name)) as f:
            return json.load(f)
    except Exception as e:
        return {"error": str(e)}
figures = {}
for b in load("bench.json").get("benchmarks", []):
    if b.get("run_type") != "aggregate":
        continue
    case = b["run_name"].split("/iterations")[0].replace("BM_Forward/", "")
    figures.setdefault(case, {})[b["aggregate_name"]] = b.get("s_per_frame")
def verdict(name):
    j = load(name)
    return {"tests": j.get("tests"), "failures": j.get("failures"), "errors": j.get("errors")}
summary = {
    "device": open(os.path.join(out, "device.txt")).read().strip(),
    "parity_test": verdict("parity.json"),
    "precision_test": verdict("precision.json"),
    "cuda_graph_tests": verdict("graphs.json"),
    "s_per_frame": figures,
}
with open(os.path.join(out, "gpu.json"), "w") as f:
    json.dump(summary, f, indent=2)
print(json.dumps(summary, indent=2))
PY
exit $status
