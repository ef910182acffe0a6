#!/usr/bin/env bash
# The highway-env figures over seeds: for each scenario and seed, a fresh planner-svc on the scenario's road and
# one run of highway_peer.py against it; prints one JSON line per run.
#   tests/python/highway_seeds.sh [SEEDS] [PYTHON] [PLANNER]   (defaults: 10, target/lap-python/bin/python,
#                                                              target/release/planner-svc)
set -euo pipefail
cd "$(dirname "$0")/../.."
seeds=${1:-10}
python=${2:-target/lap-python/bin/python}
planner=${3:-target/release/planner-svc}
port=17490
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
for scenario in "highway-v0 60" "two-way-v0 20"; do
  set -- $scenario
  env=$1 seconds=$2
  width=$("$python" tests/python/highway_peer.py --env "$env" --write-track "$work/$env.txt" | "$python" -c 'import json,sys; print(json.load(sys.stdin)["width_m"])')
  echo "{\"track\": \"$work/$env.txt\", \"track_width\": $width, \"zenoh\": {\"listen\": [\"tcp/127.0.0.1:$port\"]}}" > "$work/$env.json"
  for seed in $(seq 1 "$seeds"); do
    "$planner" --config "$work/$env.json" > "$work/planner.log" 2>&1 &
    service=$!
    sleep 1.5
    timeout 600 "$python" tests/python/highway_peer.py --connect "tcp/127.0.0.1:$port" --env "$env" --seed "$seed" --seconds "$seconds"
    kill -INT "$service"
    wait "$service" || true
  done
done
