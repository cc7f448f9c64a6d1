#!/usr/bin/env bash
# The PettingZoo host's speed against in-process stepping (scripts/bench_host.py), with
# mpe2 installed into a venv of the cache once.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$here"
source scripts/env.sh
setup_env
cargo build --release --quiet -p launcher -p agent -p env-server
venv="$CLUSTERCOMM_CACHE/host-bench-zenoh-$ZENOH_PY_VERSION-pettingzoo-$PETTINGZOO_VERSION-mpe2-1.2.0"
ensure_venv "$venv" "eclipse-zenoh==$ZENOH_PY_VERSION" "pettingzoo==$PETTINGZOO_VERSION" "mpe2==1.2.0"
export CLUSTERCOMM_HOST_PYTHON="$venv/bin/python"
exec "$venv/bin/python" scripts/bench_host.py "$CARGO_TARGET_DIR/release/launcher" "$@"
