#!/usr/bin/env bash
# The whole test suite: installs what is missing, builds Release, runs every test with CTest.
# Parity tests read ../shared/fixtures/parity-tiny and skip with a message where it is absent.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/build.sh
ctest --test-dir build --output-on-failure --parallel "${SM4DEPTH_TEST_JOBS:-2}" "$@"
