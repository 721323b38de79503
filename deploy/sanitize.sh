#!/usr/bin/env bash
# Sanitizer builds of srdh, each with its own build directory:
#   deploy/sanitize.sh          ASan + UBSan (gcc) into build-sanitize, then the whole ctest suite
#   deploy/sanitize.sh --tsan   TSan into build-tsan, then the tests written for it: the store,
#                               rebuild manager, stats and snapshot swap under many threads,
#                               without gRPC (tests/service/concurrency_test.cc), and the embedded
#                               library swapping its tree under queries (local_tracer_test)
# Debian's gRPC, absl, TBB and Embree are not instrumented; tests/sanitizers/*.supp holds the
# suppressions for those system libraries, each with its reason. Our own code has none.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
"$root/deploy/install-deps.sh"
"$root/deploy/install-go-tools.sh"
supp="$root/tests/sanitizers"
launcher=""; command -v ccache >/dev/null && launcher=ccache  # compiles through ccache when present
if [[ ${1:-} == --tsan ]]; then
  b="$root/build-tsan"
  cmake -S . -B "$b" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo -DCMAKE_CXX_COMPILER_LAUNCHER="$launcher" \
    -DCMAKE_CXX_FLAGS="-fsanitize=thread -fno-omit-frame-pointer -g" -DCMAKE_EXE_LINKER_FLAGS="-fsanitize=thread" >/dev/null
  cmake --build "$b" --target concurrency_test ray_io_test local_tracer_test -j "$(nproc)"
  # history_size=7: the stack of an access a while back (a TBB worker's, in a call that has
  # returned) is kept, so that the suppression for TBB's own synchronisation can match it.
  export TSAN_OPTIONS="suppressions=$supp/tsan.supp halt_on_error=0 exitcode=66 second_deadlock_stack=1 history_size=7"
  cd "$b"
  ctest --output-on-failure -R '^(concurrency_test|ray_io_test|local_tracer_test)$' --timeout 900
  exit
fi
b="$root/build-sanitize"
cmake -S . -B "$b" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo -DCMAKE_CXX_COMPILER_LAUNCHER="$launcher" \
  -DCMAKE_CXX_FLAGS="-fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer -g" \
  -DCMAKE_EXE_LINKER_FLAGS="-fsanitize=address,undefined" >/dev/null
cmake --build "$b" -j "$(nproc)"
# Servers started by the tests inherit these; a report makes the process exit non-zero.
export ASAN_OPTIONS="detect_leaks=1:abort_on_error=0:exitcode=66"
export LSAN_OPTIONS="suppressions=$supp/lsan.supp:print_suppressions=0"
export UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1:suppressions=$supp/ubsan.supp"
cd "$b"
ctest --output-on-failure -j "$(nproc)" --timeout 1800
