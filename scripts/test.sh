#!/usr/bin/env bash
# The whole test suite: installs what is missing, builds Release, runs every test with CTest,
# then builds and runs the container image (deploy/test-image.sh, time-boxed to 30 minutes).
# Parity tests read ../shared/fixtures/parity-tiny and skip with a message where it is absent.
# SM4DEPTH_SKIP_IMAGE=1 leaves the image out (and says so).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/build.sh
ctest --test-dir build --output-on-failure --parallel "${SM4DEPTH_TEST_JOBS:-2}" "$@"
if [ "${SM4DEPTH_SKIP_IMAGE:-0}" = 1 ]; then
  echo "test.sh: the container image test was skipped (SM4DEPTH_SKIP_IMAGE=1)"
else
  timeout --kill-after=30 1800 bash deploy/test-image.sh ||
    { rc=$?; [ "$rc" = 124 ] && echo "test.sh: deploy/test-image.sh ran past 30 minutes" >&2; exit "$rc"; }
fi
