#!/usr/bin/env bash
# CTest install_consumer: `cmake --install` into a fresh prefix, then a program of one's own
# configured against that prefix alone (find_package(sm4depth CONFIG), sm4depth::client) sends a
# frame to the installed sm4depth-server and gets its depth.
#   tests/install_consumer/run.sh BUILD_DIR SOURCE_DIR
set -euo pipefail
build=$1
src=$2
work=$(mktemp -d /tmp/sm4depth-install.XXXXXX)
server_pid=
cleanup() {
  if [ -n "$server_pid" ]; then
    kill "$server_pid" 2>/dev/null || true
    wait "$server_pid" 2>/dev/null || true
  fi
  rm -rf "$work"
}
trap cleanup EXIT
fail() { echo "install_consumer: $*" >&2; exit 1; }

prefix=$work/prefix
if ! cmake --install "$build" --prefix "$prefix" > "$work/install.log" 2>&1; then
  cat "$work/install.log"; fail "cmake --install failed"
fi
for f in bin/sm4depth bin/sm4depth-server lib/frei0r-1/sm4depth.so include/sm4depth/client.h \
         lib/cmake/sm4depth/sm4depthConfig.cmake lib/cmake/sm4depth/sm4depthConfigVersion.cmake; do
  [ -e "$prefix/$f" ] || fail "not installed: $f"
done
# The in-process library is not installed, nor are the headers that only it needs.
for f in include/sm4depth/embedded.h include/sm4depth/depth_model.h; do
  [ ! -e "$prefix/$f" ] || fail "installed without its library: $f"
done

if ! cmake -S "$src/tests/install_consumer" -B "$work/consumer" -DCMAKE_PREFIX_PATH="$prefix" \
       -DCMAKE_BUILD_TYPE=Release > "$work/configure.log" 2>&1; then
  cat "$work/configure.log"; fail "find_package(sm4depth) against the prefix failed"
fi
if ! cmake --build "$work/consumer" > "$work/build.log" 2>&1; then
  cat "$work/build.log"; fail "the consumer did not build"
fi

"$prefix/bin/sm4depth-server" --listen 127.0.0.1:0 --metrics-listen 127.0.0.1:0 \
  --random-weights tiny > /dev/null 2> "$work/server.log" &
server_pid=$!
port=
for _ in $(seq 1 600); do
  if grep -q SERVING "$work/server.log"; then
    port=$(grep -oE '\(port [0-9]+\)' "$work/server.log" | head -1 | grep -oE '[0-9]+')
    [ -n "$port" ] && break
  fi
  if ! kill -0 "$server_pid" 2>/dev/null; then
    cat "$work/server.log"; fail "the installed server exited"
  fi
  sleep 0.1
done
[ -n "$port" ] || { cat "$work/server.log"; fail "the installed server did not start serving"; }

out=$("$work/consumer/depth_of_one_frame" "127.0.0.1:$port") || fail "no depth: $out"
echo "$out"
case $out in
  "depth 320x240 median "*" m") ;;
  *) fail "unexpected answer: $out" ;;
esac
"$prefix/bin/sm4depth" health "127.0.0.1:$port" || fail "the installed CLI did not reach the server"
echo "install_consumer: the installed library, server and CLI work from $prefix"
