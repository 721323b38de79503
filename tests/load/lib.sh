# Shared by the load and fault campaigns: a release srdh-server on loopback, its RSS, and
# the rays and answers the campaigns compare. Source it; it needs $root and $work set.
bin="$root/build"
srdh="$bin/client/srdh"
tool="$bin/server/srdh-tool"

start_server() {  # data-dir [flags...]; sets $server_pid and $SRDH_SERVER
  local data=$1
  shift
  rm -f "$work/port"
  "$bin/server/srdh-server" --listen 127.0.0.1:0 --data-dir "$data" --port-file "$work/port" "$@" 2>>"$work/server.log" &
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
