#!/usr/bin/env bash
# The network alone against the authors' network, alternated in one run (docs/PERFORMANCE.md,
# "bf16" and "The authors' network"): per round, bench_forward's fp32 and bf16 batch-1 medians
# of 5, then the authors' PyTorch network, 5 runs; ROUNDS rounds in CI's OpenBLAS environment
# (as the environment sets it), then as many with OpenBLAS's own kernel choice.
#   AUTHORS=/path/to/time_authors.py bash bench/compare_authors.sh [ROUNDS (2)]
# time_authors.py times their SM4Depth/networks/ (github.com/1hao-Liu/SM4Depth, not part of this
# repository) with Debian's python3-torch; it prints one "run I SECONDS" line per timed pass.
# Prints one line per program and round, then medians over the rounds' runs and the ratios.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds="${1:-2}"
authors="${AUTHORS:?AUTHORS=/path/to/time_authors.py (the authors network timer)}"
# Debian's python3 (python3-torch is Debian's): TRAP, a `python3` earlier on PATH (a pyenv
# shim here) has no torch, and its failure would leave the authors' column empty.
python="${PYTHON:-/usr/bin/python3}"
[ -x build/bin/bench_forward ] || { echo "compare_authors: build first (bash scripts/build.sh)" >&2; exit 2; }
[ -f "$authors" ] || { echo "compare_authors: $authors: no such file" >&2; exit 2; }
out=$(mktemp)
trap 'rm -f "$out"' EXIT
ours() {  # environment prefix..., prints every repetition's seconds per frame, one per line
  "$@" build/bin/bench_forward --benchmark_filter="BM_Forward/$precision/batch:1/" \
    --benchmark_repetitions=5 2>/dev/null | awk '$1 ~ /real_time$/ {print $2}'
}
for env_name in ci own; do
  envs=(env)
  [ "$env_name" = own ] && envs=(env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE)
  for r in $(seq "$rounds"); do
    for precision in fp32 bf16; do
      ours "${envs[@]}" | sed "s/^/$env_name $precision /" >>"$out"
    done
    "${envs[@]}" "$python" "$authors" --batch 1 --runs 5 2>/dev/null |
      awk '/^run/ {print $NF}' | sed "s/^/$env_name authors /" >>"$out"
    echo "round $r ($env_name): $(grep -c "^$env_name " "$out") timings so far" >&2
  done
done
summary() {  # env program -> "median (min - max) n"
  awk -v e="$1" -v p="$2" '$1 == e && $2 == p {print $3}' "$out" | sort -g |
    awk '{v[NR] = $1} END {m = (NR % 2) ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2;
         printf "%.3f (%.3f - %.3f) n=%d", m, v[1], v[NR], NR}'
}
for env_name in ci own; do
  label="CI's OPENBLAS_CORETYPE=${OPENBLAS_CORETYPE:-unset}"
  [ "$env_name" = own ] && label="OpenBLAS's own kernels"
  f=$(summary "$env_name" fp32) b=$(summary "$env_name" bf16) a=$(summary "$env_name" authors)
  ratio() { awk -v x="${1%% *}" -v y="${a%% *}" 'BEGIN {printf "%.2f", x / y}'; }
  echo "$label: fp32 $f; bf16 $b; authors' fp32 $a; ratio fp32 $(ratio "$f"), bf16 $(ratio "$b")"
done
