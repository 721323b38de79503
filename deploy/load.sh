#!/usr/bin/env bash
# Load: ghz drives Occluded with 4096-ray batches at 50 concurrent connections for SECONDS
# (default 60) against a release srdh-server on loopback, while the server's RSS is sampled
# every second. Reports errors, p50/p99 latency, throughput, and RSS from the 10th second on;
# fails on any error or when a sample after the 10th second is more than 10% off the RSS at it.
#   deploy/load.sh [SECONDS] [SCENE_DIR]      (default scene: the bundled room)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
seconds="${1:-60}"
"$root/deploy/install-deps.sh" >/dev/null
"$root/deploy/install-go-tools.sh" >/dev/null
"$root/deploy/build.sh" >/dev/null
work="$root/build/load"
rm -rf "$work" && mkdir -p "$work"
source "$root/tests/load/lib.sh"
scene="${2:-$bin/bundled-scenes/room}"
start_server "$work/data" --auto-rebuild false
trap 'stop_server' EXIT
id=$("$srdh" upload "$scene" | tail -n 1)
view_rays "$scene" "$work/batch.rays" 4096
ghz_request "$id" "$work/batch.rays" TREE_SAH "$work/request.json"
( t=0; while kill -0 "$server_pid" 2>/dev/null; do echo "$t $(rss_mib "$server_pid")"; sleep 1; t=$((t + 1)); done ) >"$work/rss.txt" &
sampler=$!
"$root/.tools/ghz" --insecure --proto "$root/proto/srdh/v1/srdh.proto" --import-paths "$root/proto" \
  --call srdh.v1.Srdh.Occluded -D "$work/request.json" --connections 50 --concurrency 50 \
  --duration "${seconds}s" --duration-stop wait --max-recv-message-size 64MB --max-send-message-size 64MB --format json -o "$work/ghz.json" \
  "$SRDH_SERVER" || true
kill "$sampler" 2>/dev/null || true
python3 - "$work/ghz.json" "$work/rss.txt" "$seconds" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
rss = [tuple(map(float, l.split())) for l in open(sys.argv[2]) if l.strip()]
after = [m for t, m in rss if t >= 10]
lat = {d["percentage"]: d["latency"] / 1e6 for d in r.get("latencyDistribution") or []}
errors = sum(v for k, v in (r.get("statusCodeDistribution") or {}).items() if k != "OK")
ok = (r.get("statusCodeDistribution") or {}).get("OK", 0)
print(f"requests {r['count']}, OK {ok}, errors {errors} {r.get('errorDistribution') or ''}")
print(f"throughput {r['rps']:.1f} batches/s = {r['rps'] * 4096 / 1e6:.2f} Mrays/s; latency p50 {lat.get(50, 0):.2f} ms, p99 {lat.get(99, 0):.2f} ms")
if after:
    # Flat: every sample from the 10th second on within 10% of the 10th second's.
    ref, lo, hi = after[0], min(after), max(after)
    print(f"RSS at 10 s {ref:.1f} MiB; from then on {lo:.1f} to {hi:.1f} MiB ({(lo / ref - 1) * 100:+.1f}% / {(hi / ref - 1) * 100:+.1f}%); "
          f"at the end {after[-1]:.1f} MiB; peak {max(m for _, m in rss):.1f} MiB")
    flat = lo >= 0.9 * ref and hi <= 1.1 * ref
else:
    flat = True
sys.exit(0 if errors == 0 and ok > 0 and flat else 1)
PY
