#!/usr/bin/env bash
# Resident memory of `mapswarm serve` over many finished missions, with the live Rerun
# proxy off and on (its history capped by --rerun-memory-mb). Usage:
#   scripts/measure-service-memory.sh PATH/TO/mapswarm [MISSIONS] [ROBOTS] [HORIZON]
set -euo pipefail
binary="$1"; missions="${2:-300}"; robots="${3:-80}"; horizon="${4:-15}"
cd "$(dirname "$0")/.."
run() {
  local label="$1"; shift
  local data; data=$(mktemp -d)
  local port; port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  MAPSWARM_ASSETS="$PWD/assets" "$binary" serve --bind "127.0.0.1:$port" --data "$data" --queue 500 "$@" 2>/dev/null &
  local pid=$!
  until curl -fs "http://127.0.0.1:$port/api/health" >/dev/null; do sleep 0.1; done
  for k in $(seq "$missions"); do
    curl -fs -XPOST -H 'content-type: application/json' \
      -d "{\"robots\": $robots, \"horizon\": $horizon, \"index\": $((k % 100))}" \
      "http://127.0.0.1:$port/api/missions" >/dev/null
    # one at a time, so that the count of finished missions is exact
    until [ "$(curl -fs "http://127.0.0.1:$port/api/health" | python3 -c 'import sys, json; print(json.load(sys.stdin)["unfinished_jobs"])')" = 0 ]; do sleep 0.02; done
    case $k in 10|50|100|200|300|500|1000)
      echo "$label: after $k missions VmRSS $(awk '/VmRSS/ {print $2}' /proc/$pid/status) KiB";;
    esac
  done
  kill -TERM $pid; wait $pid || true; rm -rf "$data"
}
run "no live proxy" --no-rerun-live

run "live proxy, 64 MiB history" --rerun-port "$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')" --rerun-memory-mb 64
