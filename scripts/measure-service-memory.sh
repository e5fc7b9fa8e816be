#!/usr/bin/env bash
# Resident memory of `mapswarm serve` over many finished missions, with the live Rerun
# proxy off and on (its history capped by --rerun-memory-mb). Missions are posted in
# rounds of AT_ONCE (1: one at a time) and the RSS is printed after each round has
# finished. Usage:
#   scripts/measure-service-memory.sh PATH/TO/mapswarm [MISSIONS] [ROBOTS] [HORIZON] [AT_ONCE]
set -euo pipefail
binary="$1"; missions="${2:-120}"; robots="${3:-100}"; horizon="${4:-100}"; at_once="${5:-30}"
cd "$(dirname "$0")/.."
free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
unfinished() { curl -fs "http://127.0.0.1:$1/api/health" | python3 -c 'import sys, json; print(json.load(sys.stdin)["unfinished_jobs"])'; }
run() {
  local label="$1"; shift
  local data; data=$(mktemp -d)
  local port; port=$(free_port)
  MAPSWARM_ASSETS="$PWD/assets" "$binary" serve --bind "127.0.0.1:$port" --data "$data" --queue 500 "$@" 2>/dev/null &
  local pid=$!
  until curl -fs "http://127.0.0.1:$port/api/health" >/dev/null; do sleep 0.1; done
  echo "$label: after 0 missions VmRSS $(awk '/VmRSS/ {print $2}' /proc/$pid/status) KiB"
  local k=0
  while [ "$k" -lt "$missions" ]; do
    for _ in $(seq "$at_once"); do
      k=$((k + 1))
      curl -fs -XPOST -H 'content-type: application/json' \
        -d "{\"robots\": $robots, \"horizon\": $horizon, \"index\": $((k % 100))}" \
        "http://127.0.0.1:$port/api/missions" >/dev/null
    done
    until [ "$(unfinished "$port")" = 0 ]; do sleep 0.05; done
    echo "$label: after $k missions VmRSS $(awk '/VmRSS/ {print $2}' /proc/$pid/status) KiB"
  done
  kill -TERM $pid; wait $pid || true; rm -rf "$data"
}
run "no live proxy" --no-rerun-live
run "live proxy, 64 MiB history" --rerun-port "$(free_port)" --rerun-memory-mb 64
