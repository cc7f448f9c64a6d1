#!/usr/bin/env bash
# The figures of the agents issue, as real multi-process runs on this machine:
# ClosedRooms cluster vs none over 3 seeds, Bottleneck with 2 agents, and the default
# 4-agent Bottleneck. Prints one Markdown row per run from its summary.json.
#   scripts/agent-figures.sh [OUT_DIR]     (default runs/figures)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/figures}
mkdir -p "$out"
./run.sh build >/dev/null
bin=$(source scripts/env.sh && setup_env && echo "$CARGO_TARGET_DIR/release")
run() { # name, launcher args...
    local name=$1; shift
    [ -f "$out/$name/summary.json" ] || "$bin/launcher" up --quiet --run-dir "$out/$name" "$@" >/dev/null
}
for seed in 0 1 2; do
    run "closedrooms-cluster-s$seed" --env closedrooms --comm cluster --seed "$seed"
    run "closedrooms-none-s$seed" --env closedrooms --comm none --seed "$seed"
done
run bottleneck2-cluster-s0 --env bottleneck --agents 2 --comm cluster
run bottleneck4-cluster-s0 --env bottleneck --agents 4 --comm cluster
echo "| run | env steps | wall s | env steps/s | eval reward | eval success | eval steps |"
echo "|---|---|---|---|---|---|---|"
for d in "$out"/*/; do
    python3 - "$d" <<'PY'
import json, os, sys
d = sys.argv[1]
s = json.load(open(os.path.join(d, "summary.json")))
e = s.get("eval") or {}
print(f"| {os.path.basename(d.rstrip('/'))} | {s['env_steps']} | {s['wall_seconds']:.1f} | {s['env_steps_per_sec']:.0f} | "
      f"{e.get('mean_reward', float('nan')):.3f} | {e.get('success_rate', float('nan')):.3f} | {e.get('mean_steps', float('nan')):.2f} |")
PY
done
