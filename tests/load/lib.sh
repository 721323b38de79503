# Shared by the load and fault campaigns: a release srdh-server on loopback, its RSS, and
# the rays and answers the campaigns compare. Source it; it needs $root and $work set.
bin="$root/build"
# Private copies of the binaries: a rebuild while a campaign runs must not swap them under it.
mkdir -p "$work/bin"
cp "$bin/server/srdh-server" "$bin/server/srdh-tool" "$bin/client/srdh" "$work/bin/"
server_bin="$work/bin/srdh-server"
srdh="$work/bin/srdh"
tool="$work/bin/srdh-tool"

start_server() {  # data-dir [flags...]; sets $server_pid and $SRDH_SERVER
  local data=$1
  shift
  rm -f "$work/port"
  "$server_bin" --listen 127.0.0.1:0 --data-dir "$data" --port-file "$work/port" "$@" 2>>"$work/server.log" &
  server_pid=$!
  for _ in $(seq 200); do [[ -s $work/port ]] && break; sleep 0.05; done
  [[ -s $work/port ]] || { echo "server did not start:"; tail -20 "$work/server.log"; return 1; }
  export SRDH_SERVER="127.0.0.1:$(cat "$work/port")"
}

stop_server() {  # [signal]
  kill "-${1:-TERM}" "$server_pid" 2>/dev/null || true
  wait "$server_pid" 2>/dev/null || true
}

rss_mib() {  # pid
  awk '/^VmRSS:/ {printf "%.1f", $2 / 1024}' "/proc/$1/status" 2>/dev/null || echo 0
}

# The first N rays of a view of a scene (N = 4096 by default).
view_rays() {  # scene out [n] [seed]
  "$tool" -q rays "$1" --view "$1/view.json" --res 128 --out "$2.all" --seed "${4:-1}"
  head -c $((${3:-4096} * 32)) "$2.all" >"$2"
  rm -f "$2.all"
}

# A ghz call-data file: one Occluded request of the rays in a .rays file (bytes as base64).
ghz_request() {  # scene-id rays-file tree out.json
  python3 - "$2" "$1" "$3" >"$4" <<'PY'
import base64, json, sys
print(json.dumps({"scene_id": sys.argv[2], "rays": base64.b64encode(open(sys.argv[1], "rb").read()).decode(), "tree": sys.argv[3]}))
PY
}
