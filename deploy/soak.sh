#!/usr/bin/env bash
# Soak: SECONDS (default 600) of mixed load against a release srdh-server on loopback under
# --memory-budget-mib BUDGET (default 512): ghz queries on a long-lived scene the whole time,
# and a loop that uploads a scene, submits rays, rebuilds, queries and deletes it. The server's
# RSS is sampled every second; fails on a failed operation, a query error, or RSS above the
# budget plus the process's own baseline (its RSS with the long-lived scene, before the loop).
#   deploy/soak.sh [SECONDS] [BUDGET_MIB]
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
seconds="${1:-600}"
budget="${2:-512}"
"$root/deploy/install-deps.sh" >/dev/null
"$root/deploy/install-go-tools.sh" >/dev/null
"$root/deploy/build.sh" >/dev/null
work="$root/build/soak"
rm -rf "$work" && mkdir -p "$work"
source "$root/tests/load/lib.sh"
start_server "$work/data" --auto-rebuild false --memory-budget-mib "$budget"
trap 'stop_server' EXIT
room="$bin/bundled-scenes/room"
id=$("$srdh" upload "$room" | tail -n 1)
view_rays "$room" "$work/batch.rays" 4096
ghz_request "$id" "$work/batch.rays" TREE_AUTO "$work/request.json"
baseline=$(rss_mib "$server_pid")
( t=0; while kill -0 "$server_pid" 2>/dev/null; do echo "$t $(rss_mib "$server_pid")"; sleep 1; t=$((t + 1)); done ) >"$work/rss.txt" &
sampler=$!
"$root/.tools/ghz" --insecure --proto "$root/proto/srdh/v1/srdh.proto" --import-paths "$root/proto" \
  --call srdh.v1.Srdh.Occluded -D "$work/request.json" --connections 4 --concurrency 8 \
  --duration "${seconds}s" --duration-stop wait --max-recv-message-size 64MB --max-send-message-size 64MB --format json -o "$work/ghz.json" \
  "$SRDH_SERVER" &
ghz=$!
cycles=0 failed=0
end=$((SECONDS + seconds))
scenes=(courtyard foliage room-huge room-far)
while ((SECONDS < end)); do
  s="$bin/bundled-scenes/${scenes[$((cycles % ${#scenes[@]}))]}"
  {
    sid=$("$srdh" upload "$s" | tail -n 1) &&
      "$tool" -q rays "$s" --view "$s/view.json" --res 48 --out "$work/train.rays" --seed $((cycles + 2)) &&
      "$srdh" rays submit "$sid" --rays "$work/train.rays" &&
      "$srdh" rebuild "$sid" --wait &&
      "$srdh" query "$sid" --rays "$work/train.rays" --out "$work/q.occ" --tree auto &&
      "$srdh" delete "$sid"
  } >>"$work/loop.log" 2>&1 || { failed=$((failed + 1)); echo "cycle $cycles failed" >>"$work/loop.log"; }
  cycles=$((cycles + 1))
done
wait "$ghz" || true
kill "$sampler" 2>/dev/null || true
echo "soak: $seconds s, $cycles upload/rays/rebuild/query/delete cycles, $failed failed (log: $work/loop.log)"
python3 - "$work/ghz.json" "$work/rss.txt" "$budget" "$baseline" "$failed" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
rss = [tuple(map(float, l.split())) for l in open(sys.argv[2]) if l.strip()]
budget, baseline, failed = float(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
errors = sum(v for k, v in (r.get("statusCodeDistribution") or {}).items() if k != "OK")
lat = {d["percentage"]: d["latency"] / 1e6 for d in r.get("latencyDistribution") or []}
peak = max(m for _, m in rss)
print(f"queries {r['count']}, errors {errors}; p50 {lat.get(50, 0):.2f} ms, p99 {lat.get(99, 0):.2f} ms")
print(f"RSS: baseline {baseline:.1f} MiB, peak {peak:.1f} MiB, last {rss[-1][1]:.1f} MiB; bound {baseline + budget:.0f} MiB (baseline + --memory-budget-mib)")
sys.exit(0 if errors == 0 and failed == 0 and peak <= baseline + budget else 1)
PY
