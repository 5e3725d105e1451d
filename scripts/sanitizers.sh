#!/usr/bin/env bash
# The scheduler, service and client tests under AddressSanitizer + UndefinedBehaviorSanitizer
# (build-asan/), and the scheduler and client-session tests without gRPC under ThreadSanitizer
# (build-tsan/; why not the gRPC client: below), each in
# its own build directory (gcc's sanitizers; core/ and LibTorch uninstrumented, see
# CMakeLists.txt). Any report fails the run. scripts/test.sh runs it, time-boxed.
#   bash scripts/sanitizers.sh [asan|tsan]...     (default: both)
set -euo pipefail
cd "$(dirname "$0")/.."
export CCACHE_DIR="${CCACHE_DIR:-$HOME/.ccache}"
jobs="${SM4DEPTH_BUILD_JOBS:-2}"
kinds=("$@")
[ ${#kinds[@]} -gt 0 ] || kinds=(asan tsan)

run() {  # BINARY: one line per binary; on failure the report (or the failures) and the log's path
  local bin="$1" log
  log="$(mktemp "/tmp/sanitizers.$(basename "$bin").XXXXXX.log")"
  if ! "$bin" >"$log" 2>&1; then
    if grep -q -E "ERROR: (Address|Leak)Sanitizer|WARNING: ThreadSanitizer|runtime error:" "$log"; then
      grep -m1 -A40 -E "ERROR: (Address|Leak)Sanitizer|WARNING: ThreadSanitizer|runtime error:" "$log" >&2
    elif grep -q "Failure" "$log"; then
      grep -A4 "Failure" "$log" | head -40 >&2
    else
      tail -40 "$log" >&2
    fi
    echo "sanitizers: FAILED: $bin (whole log: $log)" >&2
    return 1
  fi
  echo "sanitizers: $(basename "$(dirname "$(dirname "$bin")")")/$(basename "$bin"): $(grep -m1 -E '^\[  PASSED  \]' "$log")"
  rm -f "$log"
}

for kind in "${kinds[@]}"; do
  case "$kind" in
    asan)
      dir=build-asan
      cmake -S . -B "$dir" -G Ninja -DCMAKE_BUILD_TYPE=Release -DSM4DEPTH_BUILD_BENCH=OFF \
        -DSM4DEPTH_SANITIZE=address,undefined -DSM4DEPTH_CUDA_COMPILE_CHECK=OFF >/dev/null
      cmake --build "$dir" --target scheduler_test ordered_session_test client_session_test service_test \
        --parallel "$jobs"
      export ASAN_OPTIONS="detect_leaks=1:abort_on_error=0:halt_on_error=1:detect_odr_violation=0"
      export UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1"
      export LSAN_OPTIONS="suppressions=$PWD/scripts/lsan.supp:print_suppressions=0"
      run "$dir/bin/scheduler_test"
      run "$dir/bin/ordered_session_test"
      run "$dir/bin/client_session_test"
      run "$dir/bin/service_test"
      ;;
    tsan)
      dir=build-tsan
      cmake -S . -B "$dir" -G Ninja -DCMAKE_BUILD_TYPE=Release -DSM4DEPTH_BUILD_BENCH=OFF \
        -DSM4DEPTH_SANITIZE=thread -DSM4DEPTH_CUDA_COMPILE_CHECK=OFF >/dev/null
      # The scheduler, and the client sessions' own concurrency without gRPC
      # (ordered_session_test: ordering, window, delivery, cancel/fail/destroy races). TRAP: the
      # client tests that go through gRPC run on Debian's gRPC and Abseil, which are not built
      # with TSan, so TSan cannot see their synchronisation: client_session_test gave 1218
      # reports inside them, and 38 inside gRPC's inline headers even with
      # ignore_noninstrumented_modules=1. Suppressing those frames would also hide races in our
      # own callbacks (they run under the same frames), so the gRPC back end under TSan needs an
      # instrumented gRPC; it runs under ASan+UBSan above.
      cmake --build "$dir" --target scheduler_test ordered_session_test --parallel "$jobs"
      export TSAN_OPTIONS="halt_on_error=1:second_deadlock_stack=1:suppressions=$PWD/scripts/tsan.supp"
      run "$dir/bin/scheduler_test"
      run "$dir/bin/ordered_session_test"
      ;;
    *) echo "sanitizers: asan or tsan, not '$kind'" >&2; exit 2 ;;
  esac
done
