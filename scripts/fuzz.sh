#!/usr/bin/env bash
# The libFuzzer targets of fuzz/ (Debian's clang-14, -fsanitize=fuzzer,address,undefined),
# built in build-fuzz/ (fuzz/ is a CMake project of its own; the main build is untouched).
#   bash scripts/fuzz.sh build                       build only
#   bash scripts/fuzz.sh replay [TARGET...]          run every committed input of
#                                                    fuzz/corpus/<target>/ once; fails on any
#                                                    crash, sanitizer report or failed check
#                                                    (scripts/test.sh runs this, time-boxed)
#   bash scripts/fuzz.sh run [SECONDS] [TARGET...]   fuzz each target SECONDS (default 300),
#                                                    one after the other, and print its
#                                                    executions, exec/s, corpus and crashes
# Targets: request image zip pickle safetensors (default: all). A run keeps what it finds in
# build-fuzz/corpus/<target>/ (seeded from the committed corpus; not committed itself), its log
# in build-fuzz/logs/<target>.log and any crash input in build-fuzz/crashes/<target>/; it fails
# when a target crashed. SM4DEPTH_FUZZ_NICE (default 10) is the niceness of the fuzzing.
set -euo pipefail
cd "$(dirname "$0")/.."
export CCACHE_DIR="${CCACHE_DIR:-$HOME/.ccache}"
jobs="${SM4DEPTH_BUILD_JOBS:-2}"
dir=build-fuzz
all_targets=(request image zip pickle safetensors)

# halt_on_error: the first report ends the run with a crash libFuzzer saves; leaks are reported
# (libFuzzer's -detect_leaks defaults to 1 under ASan).
export ASAN_OPTIONS="${ASAN_OPTIONS:-halt_on_error=1:abort_on_error=0:detect_odr_violation=0}"
export UBSAN_OPTIONS="${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1}"

build() {
  if ! command -v clang++-14 >/dev/null; then
    echo "fuzz: clang++-14 is missing (bash scripts/install-deps.sh installs clang-14 and" \
         "libclang-rt-14-dev)" >&2
    exit 1
  fi
  cmake -S fuzz -B "$dir" -G Ninja -DCMAKE_CXX_COMPILER=clang++-14 >/dev/null
  cmake --build "$dir" --parallel "$jobs"
}

# Per-target flags (MODE: replay or run). -malloc_limit_mb=64 for the image guard: with its
# 1 Mpx limit, no allocation anywhere near 64 MB may happen, so one means a header slipped past
# the guard and a decoder sized a buffer from it. -timeout: a slow input is a finding too (the
# readers are linear in their input). -max_len=16384 when fuzzing the pickle and safetensors
# readers: their largest seeds (the fixture's 81 KB pickle, its 49 KB header) are parsed whole
# by the replay, but as parents of every mutation they cut the executions per second several
# times over; libFuzzer cuts longer seeds to the limit (a truncated file, still parsed to it).
flags_for() {
  local t="$1" mode="$2"
  local f=(-timeout=25)
  [ -f "fuzz/dict/$t.dict" ] && f+=("-dict=fuzz/dict/$t.dict")
  case "$t" in
    image) f+=(-malloc_limit_mb=64) ;;
    pickle|safetensors) [ "$mode" = run ] && f+=(-max_len=16384) ;;
  esac
  printf '%s\n' "${f[@]}"
}

# The number after the last "LABEL" in LOG (empty when there is none).
last_number() {
  { grep -oE "$1 +[0-9]+" "$2" || true; } | tail -1 | awk '{print $NF}'
}

check_targets() {
  local t
  for t in "$@"; do
    case " ${all_targets[*]} " in *" $t "*) ;; *)
      echo "fuzz: unknown target '$t' (known: ${all_targets[*]})" >&2; exit 2 ;;
    esac
    [ -d "fuzz/corpus/$t" ] || { echo "fuzz: fuzz/corpus/$t is missing" >&2; exit 1; }
  done
}

cmd="${1:-}"
[ $# -gt 0 ] && shift
case "$cmd" in
  build)
    build
    ;;
  replay)
    targets=("$@")
    [ ${#targets[@]} -gt 0 ] || targets=("${all_targets[@]}")
    check_targets "${targets[@]}"
    build
    mkdir -p "$dir/logs"
    for t in "${targets[@]}"; do
      log="$dir/logs/$t.replay.log"
      n=$(find "fuzz/corpus/$t" -type f | wc -l)
      mapfile -t f < <(flags_for "$t" replay)
      # -runs=0: execute every input of the corpus once, mutate nothing. The artifact goes to
      # build-fuzz/crashes/ so that a failing replay does not write into the work tree.
      mkdir -p "$dir/crashes/$t"
      if ! "$dir/bin/${t}_fuzzer" "${f[@]}" -runs=0 -artifact_prefix="$dir/crashes/$t/" \
           "fuzz/corpus/$t" >"$log" 2>&1; then
        grep -m1 -B2 -A40 -E "ERROR: |runtime error:|FUZZ_CHECK failed|deadly signal" "$log" >&2 ||
          tail -40 "$log" >&2
        echo "fuzz: replay FAILED: $t (whole log: $log)" >&2
        exit 1
      fi
      cov=$(grep -m1 -oE 'cov: [0-9]+ ft: [0-9]+' "$log" || true)
      echo "fuzz: replay $t: $n inputs, no crash ($cov)"
    done
    ;;
  run)
    seconds=300
    if [ $# -gt 0 ] && [[ "$1" =~ ^[0-9]+$ ]]; then seconds="$1"; shift; fi
    targets=("$@")
    [ ${#targets[@]} -gt 0 ] || targets=("${all_targets[@]}")
    check_targets "${targets[@]}"
    build
    mkdir -p "$dir/logs"
    summary=()
    failed=0
    for t in "${targets[@]}"; do
      log="$dir/logs/$t.log"
      mkdir -p "$dir/corpus/$t" "$dir/crashes/$t"
      stamp="$dir/logs/$t.start"
      touch "$stamp"
      mapfile -t f < <(flags_for "$t" run)
      echo "fuzz: $t for $seconds s (log: $log)"
      # One process, one thread: what -jobs=1 -workers=1 gives, but in the foreground, without
      # libFuzzer's fuzz-0.log in the current directory. New inputs go to the first corpus
      # directory; the committed seeds are read from the second and never written.
      rc=0
      t0=$SECONDS
      nice -n "${SM4DEPTH_FUZZ_NICE:-10}" "$dir/bin/${t}_fuzzer" "${f[@]}" \
        -max_total_time="$seconds" -print_final_stats=1 -artifact_prefix="$dir/crashes/$t/" \
        "$dir/corpus/$t" "fuzz/corpus/$t" >"$log" 2>&1 || rc=$?
      elapsed=$((SECONDS - t0))
      # Inputs libFuzzer saved during this run (crash-, leak-, timeout-, oom-, slow-unit-).
      crashes=$(find "$dir/crashes/$t" -type f -newer "$stamp" | wc -l)
      [ "$rc" = 0 ] || [ "$crashes" != 0 ] || crashes=1
      execs=$(last_number 'stat::number_of_executed_units:' "$log")
      rate=$(last_number 'stat::average_exec_per_sec:' "$log")
      cov=$(last_number 'cov:' "$log")
      corp=$({ grep -oE 'corp: [0-9]+/[0-9]+[a-zA-Z]*' "$log" || true; } | tail -1 |
        awk '{print $2}')
      if [ "$rc" != 0 ] || [ "$crashes" != 0 ]; then
        failed=1
        grep -m1 -B2 -A30 -E "ERROR: |runtime error:|FUZZ_CHECK failed|deadly signal" "$log" >&2 ||
          tail -30 "$log" >&2
        echo "fuzz: $t CRASHED (exit $rc); input(s) in $dir/crashes/$t/" >&2
      fi
      summary+=("$(printf '%-12s %8s %12s %8s %14s %6s %8s' "$t" "$elapsed" "${execs:-?}" \
        "${rate:-?}" "${corp:-?}" "${cov:-?}" "$crashes")")
    done
    echo
    printf '%-12s %8s %12s %8s %14s %6s %8s\n' target seconds executions exec/s "corpus(n/size)" \
      cov crashes
    printf '%s\n' "${summary[@]}"
    echo "($(clang++-14 --version | head -1))"
    exit "$failed"
    ;;
  *)
    echo "usage: bash scripts/fuzz.sh build | replay [TARGET...] | run [SECONDS] [TARGET...]" >&2
    exit 2
    ;;
esac
