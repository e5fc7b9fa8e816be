#!/usr/bin/env bash
# schemathesis, every check, against a real `mapswarm serve` with a token on a loopback
# port: the OpenAPI document must tell the truth about every route. Bounded in time; the
# server's job-size cap keeps the jobs it accepts small. Usage: run.sh PATH/TO/mapswarm
set -euo pipefail
cd "$(dirname "$0")"
binary="$1"
# Its own virtual environment (kept under ~/.cache between runs): no system pip needed.
venv="${HOME}/.cache/mapswarm-schemathesis"
if [ ! -x "$venv/bin/st" ]; then
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check 'schemathesis==4.32.5'
fi
st() { "$venv/bin/st" "$@"; }
data=$(mktemp -d)
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
MAPSWARM_ASSETS="$(cd ../.. && pwd)/assets" "$binary" serve --bind "127.0.0.1:$port" --data "$data" \
  --token schemathesis-token --workers 1 --eval-workers 1 --queue 4 \
  --max-job-robot-steps 20000 --disk-quota-mb 256 --no-rerun-live 2>"$data/server.log" &
server=$!
trap 'kill -TERM $server 2>/dev/null || true; wait $server 2>/dev/null || true; rm -rf "$data"' EXIT
for _ in $(seq 100); do
  curl -fsS "http://127.0.0.1:$port/api/health" >/dev/null 2>&1 && break
  sleep 0.2
done
st --config-file schemathesis.toml run "http://127.0.0.1:$port/api/openapi.json" \
  -H "Authorization: Bearer schemathesis-token" --checks all --max-examples 20 \
  --request-timeout 30 --generation-deterministic --max-time "${SCHEMATHESIS_SECONDS:-200}" --no-color
kill -0 $server  # the server is still alive after all of it
