#!/usr/bin/env bash
# One entry point that sets everything up on a fresh machine (libtorch from PyPI into a
# per-user cache, the Rust build) and then runs what you ask for.
#
#   ./run.sh launcher up --agents 4 --env bottleneck   build (release) and train a team
#   ./run.sh test                                      build and run every test
#   ./run.sh env-server ... | ./run.sh agent ...       run another binary (release)
#   ./run.sh build                                     build the release binaries only
#   ./run.sh bench-lbf [--install]                     LBF stepping speed vs Python lbforaging
#   ./run.sh tensorboard [--logdir runs]               TensorBoard over the runs' event files
#
# Caches live in ${CLUSTERCOMM_CACHE:-~/.cache/clustercomm}: the torch and TensorBoard
# installs and the cargo target folder. Nothing needs to be set by hand.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
cd "$here"
# shellcheck source=scripts/env.sh
source scripts/env.sh
setup_env

cmd=${1:-help}
[ $# -gt 0 ] && shift
case "$cmd" in
    launcher|env-server|agent)
        cargo build --release --quiet --workspace --all-targets
        # A PettingZoo environment is served by the Python host: its packages, once.
        case " $* " in
            *pettingzoo:*)
                ensure_pyclient
                export CLUSTERCOMM_HOST_PYTHON=${CLUSTERCOMM_HOST_PYTHON:-$CLUSTERCOMM_PYCLIENT_PYTHON}
                ;;
        esac
        exec "$CARGO_TARGET_DIR/release/$cmd" "$@"
        ;;
    build)
        cargo build --release --workspace --all-targets
        ;;
    test)
        # The end-to-end tests start the real binaries, so build them first. Every build
        # here is the same one (release, whole workspace, all targets): the dev-only
        # dependencies change the features of shared ones, so a binaries-only build would
        # compile zenoh and its tree a second time for the tests.
        cargo build --release --workspace --all-targets
        # TensorBoard's own reader checks the event files (tests/tests/tensorboard.rs);
        # a Python agent takes a seat in a Rust team (tests/tests/mixed_team.rs).
        ensure_tensorboard
        ensure_pyclient
        log=$(mktemp)
        trap 'rm -f "$log"' EXIT
        set +e
        cargo test --release --workspace --all-targets --no-fail-fast "$@" 2>&1 | tee "$log"
        status=${PIPESTATUS[0]}
        set -e
        read -r passed failed ignored < <(grep -E '^test result:' "$log" |
            sed -E 's/.* ([0-9]+) passed; ([0-9]+) failed; ([0-9]+) ignored.*/\1 \2 \3/' |
            awk '{p += $1; f += $2; i += $3} END {print p + 0, f + 0, i + 0}')
        # Ignored: the opt-in suites that were not opted in (see README, "Tests").
        echo "summary: $passed passed, $failed failed, $ignored skipped"
        exit "$status"
        ;;
    tensorboard)
        ensure_tensorboard
        [ $# -eq 0 ] && set -- --logdir runs
        exec "$CLUSTERCOMM_TB" "$@"
        ;;
    bench-lbf)
        exec bash scripts/bench-lbf.sh "$@"
        ;;
    help|-h|--help)
        sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'
        ;;
    *)
        echo "unknown command '$cmd'; try ./run.sh help" >&2
        exit 2
        ;;
esac
