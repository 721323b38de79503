#!/usr/bin/env bash
# Builds the libFuzzer targets of tests/fuzz with clang, ASan and UBSan into ./build-fuzz and
# runs each for SECONDS (default 60), NPROC at a time, from the seed corpora that
# tests/fuzz/make_seeds.py writes (the bundled scenes and small hand-made inputs).
# Findings (crashes, hangs over 10 s, leaks, UBSan reports) land in build-fuzz/findings/ and
# fail the run. A summary table of executions goes to build-fuzz/fuzz-results.md.
#   deploy/fuzz.sh 20                  # the smoke that deploy/test.sh --full runs
#   deploy/fuzz.sh 3600 fuzz_gltf      # one target for an hour
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
seconds="${1:-60}"
shift || true
cd "$root"
command -v clang++ >/dev/null && [[ -d /usr/lib/llvm-14/lib/clang ]] || "$root/deploy/install-deps.sh"
b="$root/build-fuzz"
launcher=""; command -v ccache >/dev/null && launcher=ccache  # compiles through ccache when present
flags="-fsanitize=address,undefined,fuzzer-no-link -fno-sanitize-recover=undefined -fno-omit-frame-pointer -g"
CC=clang CXX=clang++ cmake -S . -B "$b" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo -DSRDH_FUZZ=ON \
  -DCMAKE_CXX_COMPILER_LAUNCHER="$launcher" -DCMAKE_CXX_FLAGS="$flags" -DCMAKE_EXE_LINKER_FLAGS="-fsanitize=address,undefined" >/dev/null
cmake --build "$b" --target fuzz_all bundled_scenes -j "$(nproc)" | grep -v "^\[" || true
targets=("$@")
((${#targets[@]})) || targets=(fuzz_gltf fuzz_glb fuzz_obj fuzz_rays fuzz_manifest fuzz_upload fuzz_rpc fuzz_tree_bundle)
rm -rf "$b/seeds" && python3 tests/fuzz/make_seeds.py "$b/seeds" "$b/bundled-scenes"
# The tree bundle's seeds are encoded by the engine itself (fuzz_tree_bundle.cc).
mkdir -p "$b/seeds/fuzz_tree_bundle" && SRDH_FUZZ_WRITE_SEEDS="$b/seeds/fuzz_tree_bundle" "$b/tests/fuzz/fuzz_tree_bundle"
mkdir -p "$b/findings" "$b/logs"
export ASAN_OPTIONS="detect_leaks=1:allocator_may_return_null=1:abort_on_error=0"
export LSAN_OPTIONS="suppressions=$root/tests/sanitizers/lsan.supp:print_suppressions=0"
export UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1:suppressions=$root/tests/sanitizers/ubsan.supp"

run() {  # target
  local t=$1
  mkdir -p "$b/corpus/$t"
  "$b/tests/fuzz/$t" -max_total_time="$seconds" -timeout=10 -rss_limit_mb=3072 -malloc_limit_mb=3072 \
    -print_final_stats=1 -artifact_prefix="$b/findings/$t-" "$b/corpus/$t" "$b/seeds/$t" >"$b/logs/$t.log" 2>&1
}
pids=()
status=0
for t in "${targets[@]}"; do
  run "$t" & pids+=($!)
  if ((${#pids[@]} >= $(nproc))); then wait "${pids[0]}" || status=1; pids=("${pids[@]:1}"); fi
done
for p in "${pids[@]}"; do wait "$p" || status=1; done

{
  echo "| target | seconds | executions | exec/s | corpus | findings |"
  echo "|---|---|---|---|---|---|"
  for t in "${targets[@]}"; do
    log="$b/logs/$t.log"
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | awk '{print $2}' | tail -1)
    rate=$(grep -o 'stat::average_exec_per_sec: *[0-9]*' "$log" | awk '{print $2}' | tail -1)
    corpus=$(find "$b/corpus/$t" -type f | wc -l)
    found=$(find "$b/findings" -name "$t-*" -type f | wc -l)
    echo "| $t | $seconds | ${execs:-?} | ${rate:-?} | $corpus | $found |"
  done
} | tee "$b/fuzz-results.md"
if ((status)); then
  echo "fuzz: FINDINGS (see $b/findings and $b/logs):" >&2
  for t in "${targets[@]}"; do grep -l -E "ERROR: (AddressSanitizer|LeakSanitizer|libFuzzer)|runtime error|SUMMARY" "$b/logs/$t.log" 2>/dev/null; done >&2 || true
  exit 1
fi
echo "fuzz: ${#targets[@]} targets, no findings"
