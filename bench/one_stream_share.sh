#!/usr/bin/env bash
# One stream's throughput as a share of 1 / (the network's time per frame alone), the issue-12
# target (>= 97 %), measured in alternation: the network alone (bench_forward, batch 1, the
# mean of 10 back-to-back forwards), one in-process stream with a window of 2 (sm4depth bench),
# the network alone again, and so on; each stream is compared with the mean of the two timings
# around it, so that the machine's drift (10-20 % within minutes here) moves both sides of a
# round alike.
# TRAP (protocol): 1 / (network time per frame) is the throughput of forwards run back to back,
# that is 1 / their MEAN time. The median is lower here (the forward's times are skewed to the
# right: median 0.541 s, mean 0.557 s over 12 on 2026-12-15), so comparing the stream, which
# pays every slow forward, with 1 / median understated its share by about 3 %.
#   bash bench/one_stream_share.sh [ROUNDS (5)] [SECONDS per window (20)] [PRECISION (bf16)]
# Prints one line per round and the median share over the rounds. Run nothing else meanwhile.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds="${1:-5}" seconds="${2:-20}" precision="${3:-bf16}"
bin=build/bin
for b in bench_forward sm4depth; do
  [ -x "$bin/$b" ] || { echo "one_stream_share: $bin/$b is missing: bash scripts/build.sh" >&2; exit 2; }
done
alone() {  # the network alone: bench_forward's batch-1 mean of 10, seconds per frame
  "$bin/bench_forward" --benchmark_filter="BM_Forward/$precision/batch:1/" \
    --benchmark_repetitions=10 2>/dev/null | awk '/_mean/ {print $2; exit}'
}
shares=()
before=$(alone)
for r in $(seq "$rounds"); do
  # Not stable within --max-windows still prints its report (exit 1): the round counts anyway.
  report=$("$bin/sm4depth" bench --random-weights base07 --precision "$precision" --streams 1 \
             --window 2 --seconds "$seconds" --max-windows 4 2>/dev/null || true)
  after=$(alone)
  fps=$(awk '/^throughput/ {print $2; exit}' <<<"$report")
  inference=$(sed -n 's/.*inference \([0-9.]*\) ms.*/\1/p' <<<"$report" | head -1)
  busy=$(sed -n 's/^network *busy \([0-9.]*\) %.*/\1/p' <<<"$report" | head -1)
  [ -n "$fps" ] || { echo "one_stream_share: round $r: sm4depth bench printed no result" >&2; exit 1; }
  # The network alone just before and just after the stream: their mean brackets its drift.
  share=$(awk -v f="$fps" -v a="$before" -v b="$after" 'BEGIN {printf "%.1f", 50 * f * (a + b)}')
  shares+=("$share")
  echo "round $r: network alone ${before} s before, ${after} s after; one stream ${fps} frames/s" \
       "(network in the service ${inference} ms/frame, busy ${busy} %); share ${share} %"
  before=$after
done
median=$(printf '%s\n' "${shares[@]}" | sort -g | awk '{v[NR] = $1} END {print (NR % 2) ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2}')
echo "one stream, $precision, window 2: median share ${median} % of 1 / (network alone) over $rounds rounds" \
     "(min $(printf '%s\n' "${shares[@]}" | sort -g | head -1), max $(printf '%s\n' "${shares[@]}" | sort -g | tail -1))"
