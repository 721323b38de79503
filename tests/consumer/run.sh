#!/usr/bin/env bash
# Installs the client into a scratch prefix, builds tests/consumer against it twice (CMake's
# find_package, and plain g++ with pkg-config), and runs both against a real server.
# Usage: run.sh BUILD_DIR SERVER_BIN SCENE
# SRDH_CONSUMER_CXXFLAGS / SRDH_CONSUMER_LDFLAGS: the flags the library was built with (a
# sanitizer build's -fsanitize=...), so that the consumer links against it.
set -euo pipefail
build=$1 server_bin=$2 scene=$3
here="$(cd "$(dirname "$0")" && pwd)"
tmp=$(mktemp -d /tmp/srdh-consumer-XXXXXX)
source "$here/../fixtures/server.sh"
trap 'stop_server; rm -rf "$tmp"' EXIT
cmake --install "$build" --prefix "$tmp/prefix" >/dev/null
cxxflags="${SRDH_CONSUMER_CXXFLAGS:-}" ldflags="${SRDH_CONSUMER_LDFLAGS:-}"
cmake -S "$here" -B "$tmp/build" -G Ninja -DCMAKE_PREFIX_PATH="$tmp/prefix" -DCMAKE_CXX_FLAGS="$cxxflags" \
  -DCMAKE_EXE_LINKER_FLAGS="$ldflags" >/dev/null
cmake --build "$tmp/build" >/dev/null
PKG_CONFIG_PATH="$tmp/prefix/lib/pkgconfig" g++ -std=c++20 $cxxflags $ldflags "$here/main.cc" -o "$tmp/consumer-pc" \
  $(PKG_CONFIG_PATH="$tmp/prefix/lib/pkgconfig" pkg-config --cflags --libs srdh-client)
server_files="$tmp"
start_server "$tmp/data"
addr=$SRDH_SERVER
"$tmp/build/consumer" "$addr" "$scene"
"$tmp/consumer-pc" "$addr" "$scene"
