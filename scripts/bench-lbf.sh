#!/usr/bin/env bash
# Compare the speed of ClusterComm's Level-based Foraging with lbforaging 2.0.0.
#
# Both step one 8x8, 2-agent, 2-food cooperative env (sight 2 / a 5x5 view) with random
# actions for a few seconds on one core, every observation encoded, and print
# env_steps_per_sec; then the ratio. Ours: `env-server bench` (release build). Theirs:
# scripts/bench_lbf.py (Foraging-2s-8x8-2p-2f-coop-v3) in the venv
# $CLUSTERCOMM_CACHE/lbforaging-venv, created and filled from PyPI with --install.
#
# Usage: scripts/bench-lbf.sh [--install] [--seconds T]

set -euo pipefail
cd "$(dirname "$0")/.."

install=0
seconds=3
while [ $# -gt 0 ]; do
    case "$1" in
        --install) install=1 ;;
        --seconds) seconds=${2:?--seconds needs a value}; shift ;;
        -h|--help) sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "unknown argument: $1 (try --help)" >&2; exit 2 ;;
    esac
    shift
done

# shellcheck source=scripts/env.sh
source scripts/env.sh
setup_env
set -euo pipefail

# One core for both, when taskset is there.
pin=()
if command -v taskset >/dev/null; then
    pin=(taskset -c 0)
fi

cargo build --release -p env-server >&2
ours=$("${pin[@]}" "$CARGO_TARGET_DIR/release/env-server" bench --env lbf --copies 1 \
    --seconds "$seconds" --json)
echo "ours:       $ours"

venv="$CLUSTERCOMM_CACHE/lbforaging-venv"
if ! "$venv/bin/python" -c 'import lbforaging' 2>/dev/null; then
    if [ "$install" = 1 ]; then
        echo "[bench-lbf] installing lbforaging 2.0.0 into $venv" >&2
        rm -rf "$venv"
        python3 -m venv "$venv"
        "$venv/bin/pip" install -q lbforaging==2.0.0
    else
        echo "[bench-lbf] lbforaging is not installed in $venv; rerun with --install to compare" >&2
        exit 0
    fi
fi
theirs=$("${pin[@]}" "$venv/bin/python" scripts/bench_lbf.py --seconds "$seconds")
echo "lbforaging: $theirs"

python3 - "$ours" "$theirs" <<'PY'
import json, sys
ours = json.loads(sys.argv[1])["env_steps_per_sec"]
theirs = json.loads(sys.argv[2])["env_steps_per_sec"]
print(json.dumps({"ours_env_steps_per_sec": round(ours),
                  "lbforaging_env_steps_per_sec": round(theirs),
                  "ratio": round(ours / theirs, 1)}))
PY
