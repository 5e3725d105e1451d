#!/usr/bin/env bash
# The whole test suite: installs what is missing, builds Release, runs every test with CTest,
# then the sanitizer builds (scripts/sanitizers.sh, time-boxed to 25 minutes), a replay of the
# fuzzers' committed corpora (scripts/fuzz.sh replay, time-boxed to 10 minutes) and the container
# image (deploy/test-image.sh, time-boxed to 30 minutes).
# Parity tests read ../shared/fixtures/parity-tiny and skip with a message where it is absent.
# SM4DEPTH_SKIP_FUZZ=1 leaves the fuzz replay out, SM4DEPTH_SKIP_IMAGE=1 the image (and say so).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/build.sh
ctest --test-dir build --output-on-failure --parallel "${SM4DEPTH_TEST_JOBS:-2}" "$@"
# Sanitizer builds in their own directories (build-asan/, build-tsan/), time-boxed to 25 min.
if [ "${SM4DEPTH_SKIP_SANITIZERS:-0}" = 1 ]; then
  echo "test.sh: the sanitizer builds were skipped (SM4DEPTH_SKIP_SANITIZERS=1)"
else
  timeout --kill-after=30 1500 bash scripts/sanitizers.sh ||
    { rc=$?; [ "$rc" = 124 ] && echo "test.sh: scripts/sanitizers.sh ran past 25 minutes" >&2; exit "$rc"; }
fi
# The libFuzzer targets (fuzz/, clang-14, build-fuzz/): every committed corpus input once.
if [ "${SM4DEPTH_SKIP_FUZZ:-0}" = 1 ]; then
  echo "test.sh: the fuzz corpus replay was skipped (SM4DEPTH_SKIP_FUZZ=1)"
else
  timeout --kill-after=30 600 bash scripts/fuzz.sh replay ||
    { rc=$?; [ "$rc" = 124 ] && echo "test.sh: scripts/fuzz.sh replay ran past 10 minutes" >&2; exit "$rc"; }
fi
if [ "${SM4DEPTH_SKIP_IMAGE:-0}" = 1 ]; then
  echo "test.sh: the container image test was skipped (SM4DEPTH_SKIP_IMAGE=1)"
else
  timeout --kill-after=30 1800 bash deploy/test-image.sh ||
    { rc=$?; [ "$rc" = 124 ] && echo "test.sh: deploy/test-image.sh ran past 30 minutes" >&2; exit "$rc"; }
fi
