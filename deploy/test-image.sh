#!/usr/bin/env bash
# The container image, proved: builds the top-level Dockerfile with docker or podman (podman is
# prepared by ../shared/tools/container-engine.sh where that exists and nothing else runs), then
#   1. the image: non-root user, HEALTHCHECK present, `ldd` finds every library of both binaries;
#   2. runs it with --read-only (no tmpfs either), the parity fixture's checkpoint mounted as
#      /models/best_ckpt, waits for the image's own health check to report healthy;
#   3. sends real frames (vtest.avi) through the client library from outside the container
#      (build/bin/container_client_for_tests): ordered answers, a bad frame answered alone, and
#      `stop` (SIGTERM) while the server holds two frames: both answered with depth;
#   4. the container exited 0 within the grace period, its log shows the drain and no
#      cancelled frame, and it wrote nothing (`diff` is empty).
# Writes the image size and build time to $SM4DEPTH_IMAGE_REPORT (default build/image-report.txt).
# Usage: bash deploy/test-image.sh      (after the build: needs build/bin/container_client_for_tests)
# Without a container engine it says so and exits 0, unless SM4DEPTH_REQUIRE_IMAGE=1 (then 1).
set -euo pipefail
cd "$(dirname "$0")/.."
root="$(pwd)"
image="${SM4DEPTH_IMAGE:-localhost/sm4depth:test}"
name="sm4depth-test-$$"
report="${SM4DEPTH_IMAGE_REPORT:-$root/build/image-report.txt}"
fixture="$root/../shared/fixtures/parity-tiny"
video=/usr/share/doc/opencv-doc/examples/data/vtest.avi
client="$root/build/bin/container_client_for_tests"
grace_s=40

say() { echo "test-image: $*"; }
fail() { echo "test-image: FAILED: $*" >&2; exit 1; }

engine=""
engine_error=""
if command -v docker >/dev/null 2>&1 && docker info >/dev/null 2>&1; then
  engine=docker
elif command -v podman >/dev/null 2>&1 && podman image exists docker.io/library/debian:bookworm; then
  engine=podman
elif [ -x "$root/../shared/tools/container-engine.sh" ] && [ "$(id -u)" = 0 ]; then
  if bash "$root/../shared/tools/container-engine.sh" >/tmp/sm4depth-container-engine.log 2>&1; then
    engine=podman
  else
    # e.g. in a chroot (../shared/tools/fresh-machine.sh), where podman cannot remount /.
    why="$(grep -m1 -E 'Error|error' /tmp/sm4depth-container-engine.log || tail -n1 /tmp/sm4depth-container-engine.log)"
    engine_error="container-engine.sh could not prepare podman here: $why"
  fi
fi
if [ -z "$engine" ]; then
  msg="${engine_error:-no container engine (docker with a running daemon, or podman with debian:bookworm)}"
  if [ "${SM4DEPTH_REQUIRE_IMAGE:-0}" = 1 ]; then fail "$msg"; fi
  say "SKIPPED: $msg"
  exit 0
fi
[ -x "$client" ] || fail "$client is missing: build first (bash scripts/build.sh)"
[ -f "$video" ] || fail "$video is missing (Debian's opencv-doc)"
[ -f "$fixture/checkpoint.pth" ] || fail "$fixture/checkpoint.pth is missing (../shared)"

build_args=(--network host -t "$image")
# podman's default OCI format drops HEALTHCHECK.
if [ "$engine" = podman ]; then build_args+=(--format docker); fi

work="$(mktemp -d /tmp/sm4depth-image.XXXXXX)"
cleanup() {
  # One at a time: `podman rm -f A B` removes neither when B is already gone.
  for c in "$name" "$name-baseline"; do $engine rm -f "$c" >/dev/null 2>&1 || true; done
  rm -rf "$work"
}
trap cleanup EXIT

say "building $image with $engine"
start=$(date +%s)
$engine build "${build_args[@]}" . >"$work/build.log" 2>&1 ||
  { tail -30 "$work/build.log" >&2; fail "the image build failed"; }
build_s=$(( $(date +%s) - start ))
size_bytes=$($engine image inspect --format '{{.Size}}' "$image")
size_mb=$(( size_bytes / 1000000 ))
mkdir -p "$(dirname "$report")"
printf 'engine %s\nbuild_seconds %s\nimage_bytes %s\n' "$engine" "$build_s" "$size_bytes" >"$report"
say "built in ${build_s} s, ${size_mb} MB"

# 1. The image itself.
user=$($engine image inspect --format '{{.Config.User}}' "$image")
[ "$user" = "10001:10001" ] || fail "image user is '$user', not 10001:10001"
$engine image inspect "$image" | grep -q '"Healthcheck"' || fail "the image has no HEALTHCHECK"
missing=$($engine run --rm --network host --no-healthcheck --entrypoint sh "$image" -c \
  'ldd /usr/local/bin/sm4depth /usr/local/bin/sm4depth-server | grep "not found" || true')
[ -z "$missing" ] || fail "libraries missing in the image: $missing"
$engine run --rm --network host --no-healthcheck --entrypoint sm4depth "$image" --version \
  >/dev/null 2>>"$work/engine.log" ||
  fail "sm4depth does not run in the image"
say "image: user 10001, HEALTHCHECK, every library present"

# 2. Read-only, the fixture's checkpoint mounted, healthy by its own check.
models="$work/models"
mkdir -p "$models"
cp "$fixture/checkpoint.pth" "$models/best_ckpt"
chmod 0755 "$work" "$models"
chmod 0644 "$models/best_ckpt"
free_port() {  # a loopback port nothing listens on (the container shares the host's network)
  local p
  while true; do
    p=$(( 20000 + RANDOM % 40000 ))
    (exec 3<>"/dev/tcp/127.0.0.1/$p") 2>/dev/null || { echo "$p"; return; }
  done
}
port=$(free_port)
mport=$(free_port)
run_args=(--detach --network host --read-only
          -e "SM4DEPTH_LISTEN=127.0.0.1:$port" -e "SM4DEPTH_METRICS_LISTEN=127.0.0.1:$mport"
          -v "$models:/models:ro")
if [ "$engine" = podman ]; then run_args+=(--read-only-tmpfs=false); fi
# The image's CMD (--checkpoint /models/best_ckpt) plus: frames wait up to 5 s for a fuller
# batch, so that two frames are still held by the server when SIGTERM comes.
$engine run --name "$name" "${run_args[@]}" "$image" --checkpoint /models/best_ckpt --max-batch-size 4 \
  --max-queue-delay-us 5000000 --shutdown-grace-ms 30000 >/dev/null 2>>"$work/engine.log" ||
  fail "the container did not start"
health=""
for _ in $(seq 90); do
  # podman runs health checks from systemd timers, which these machines lack: run it here.
  if [ "$engine" = podman ]; then $engine healthcheck run "$name" >/dev/null 2>&1 || true; fi
  health=$($engine inspect --format '{{.State.Health.Status}}' "$name" 2>/dev/null || true)
  [ "$health" = healthy ] && break
  state=$($engine inspect --format '{{.State.Status}}' "$name")
  [ "$state" = running ] || { $engine logs "$name" >&2 || true; fail "the container is $state"; }
  sleep 2
done
[ "$health" = healthy ] || { $engine logs "$name" >&2 || true; fail "never healthy ($health)"; }
say "container healthy (read-only root, fixture checkpoint on /models)"

# 3. Frames from outside, then SIGTERM with two frames held.
"$client" "127.0.0.1:$port" "$mport" "$video" \
  "$engine stop -t $grace_s $name >/dev/null 2>>$work/engine.log" ||
  { $engine logs "$name" >&2 || true; fail "the client's checks failed"; }

# 4. Exit 0 (a container still running after the grace period is killed: 137), the drain in
# the log, nothing written.
code=$($engine inspect --format '{{.State.ExitCode}}' "$name")
logs=$($engine logs "$name" 2>&1)
[ "$code" = 0 ] || { echo "$logs" >&2; fail "the container exited $code, not 0"; }
echo "$logs" | grep -q "received SIGTERM" || { echo "$logs" >&2; fail "no SIGTERM in the log"; }
echo "$logs" | grep -q "stopped" || { echo "$logs" >&2; fail "the server did not stop cleanly"; }
if echo "$logs" | grep -q "still in flight"; then echo "$logs" >&2; fail "the drain cancelled frames"; fi
# The engine itself touches /etc (mount points for hosts and resolv.conf): compare with a
# container of the same image and options that only sleeps.
$engine run --name "$name-baseline" "${run_args[@]}" --no-healthcheck \
  --entrypoint sleep "$image" 30 >/dev/null 2>>"$work/engine.log"
baseline=$($engine diff "$name-baseline" 2>/dev/null | sort || true)
$engine rm -f "$name-baseline" >/dev/null 2>&1 || true
changes=$($engine diff "$name" 2>/dev/null | sort || true)
[ "$changes" = "$baseline" ] ||
  fail "the server wrote outside its volumes: $(comm -13 <(echo "$baseline") <(echo "$changes") | tr '\n' ' ')"
say "OK: drained and exited 0; image ${size_mb} MB, built in ${build_s} s"
