# shellcheck shell=bash
# Sourced by ./run.sh and .ci/run: installs libtorch from PyPI into a per-user cache
# (once), and exports what the build needs. Nothing here needs to be set by hand.
#
#   CLUSTERCOMM_CACHE   cache folder (default ${XDG_CACHE_HOME:-~/.cache}/clustercomm)
#   CLUSTERCOMM_TORCH   cpu (default) or cuda (the full PyPI install, ~4.7 GB)
#   CLUSTERCOMM_PYTHON  python used to make the venv (default python3)

set -euo pipefail

TORCH_VERSION=2.13.0
TENSORBOARD_VERSION=2.22.0
ZENOH_PY_VERSION=1.10.2
PETTINGZOO_VERSION=1.25.0
CLUSTERCOMM_CACHE=${CLUSTERCOMM_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/clustercomm}
CLUSTERCOMM_TORCH=${CLUSTERCOMM_TORCH:-cpu}
CLUSTERCOMM_PYTHON=${CLUSTERCOMM_PYTHON:-python3}

log() { printf '[setup] %s\n' "$*" >&2; }

# ensure_torch: a venv with torch from PyPI, plus (for cpu) a libtorch "view" whose lib/
# holds only the CPU libraries, a shim libtorch.so that links libtorch_cpu alone, and the
# two small CUDA runtime libraries libtorch_cpu.so names. tch then links no CUDA library.
ensure_torch() {
    local venv="$CLUSTERCOMM_CACHE/torch-$TORCH_VERSION-$CLUSTERCOMM_TORCH"
    local view="$CLUSTERCOMM_CACHE/libtorch-$TORCH_VERSION-$CLUSTERCOMM_TORCH"
    if [ ! -f "$venv/.complete" ]; then
        command -v "$CLUSTERCOMM_PYTHON" >/dev/null || {
            log "error: $CLUSTERCOMM_PYTHON not found; install Python 3 (apt-get install python3-venv)"; return 1; }
        log "installing torch $TORCH_VERSION ($CLUSTERCOMM_TORCH) from PyPI into $venv (once)"
        rm -rf "$venv"
        mkdir -p "$CLUSTERCOMM_CACHE"
        "$CLUSTERCOMM_PYTHON" -m venv "$venv"
        if [ "$CLUSTERCOMM_TORCH" = cuda ]; then
            "$venv/bin/pip" install -q "torch==$TORCH_VERSION"
        else
            "$venv/bin/pip" install -q --no-deps "torch==$TORCH_VERSION" \
                "nvidia-cuda-runtime==13.0.*" "nvidia-cuda-cupti==13.0.*"
        fi
        touch "$venv/.complete"
    fi
    local site
    site=$(echo "$venv"/lib/python3*/site-packages)
    local torch_dir="$site/torch"
    if [ "$CLUSTERCOMM_TORCH" = cuda ]; then
        export LIBTORCH="$torch_dir"
        export CLUSTERCOMM_TORCH_LIB="$torch_dir/lib"
    else
        if [ ! -f "$view/.complete" ]; then
            log "preparing CPU libtorch view in $view"
            rm -rf "$view" "$view.tmp"
            mkdir -p "$view.tmp/lib"
            ln -s "$torch_dir/include" "$view.tmp/include"
            ln -s "$torch_dir/share" "$view.tmp/share"
            for f in libc10.so libtorch_cpu.so libgomp.so.1 libshm.so libtorch_global_deps.so; do
                [ -e "$torch_dir/lib/$f" ] && ln -s "$torch_dir/lib/$f" "$view.tmp/lib/$f"
            done
            for f in "$site"/nvidia/cu13/lib/libcudart.so.13 "$site"/nvidia/cu13/lib/libcupti.so.13; do
                ln -s "$f" "$view.tmp/lib/$(basename "$f")"
            done
            echo 'void clustercomm_libtorch_shim(void) {}' > "$view.tmp/shim.c"
            ${CC:-cc} -shared -fPIC -o "$view.tmp/lib/libtorch.so" "$view.tmp/shim.c" \
                -Wl,--no-as-needed -L"$view.tmp/lib" -ltorch_cpu -lc10 \
                -Wl,--disable-new-dtags,-rpath,"$view/lib"
            echo "$TORCH_VERSION" > "$view.tmp/build-version"
            touch "$view.tmp/.complete"
            mv "$view.tmp" "$view"
        fi
        export LIBTORCH="$view"
        export CLUSTERCOMM_TORCH_LIB="$view/lib"
    fi
    unset LIBTORCH_USE_PYTORCH
}

# ensure_venv DIR PACKAGE...: a venv in DIR with PACKAGEs from PyPI, made once (DIR/.complete
# marks a finished install, so an interrupted one starts over).
ensure_venv() {
    local venv=$1
    shift
    if [ ! -f "$venv/.complete" ]; then
        command -v "$CLUSTERCOMM_PYTHON" >/dev/null || {
            log "error: $CLUSTERCOMM_PYTHON not found; install Python 3 (apt-get install python3-venv)"; return 1; }
        log "installing $* from PyPI into $venv (once)"
        rm -rf "$venv"
        mkdir -p "$CLUSTERCOMM_CACHE"
        "$CLUSTERCOMM_PYTHON" -m venv "$venv"
        "$venv/bin/pip" install -q "$@"
        touch "$venv/.complete"
    fi
}

# ensure_tensorboard: TensorBoard from PyPI, for `./run.sh tensorboard` and for the test
# that reads the event files back with TensorBoard's own reader; exports
# CLUSTERCOMM_TB_PYTHON (its python) and CLUSTERCOMM_TB (its tensorboard command).
ensure_tensorboard() {
    local venv="$CLUSTERCOMM_CACHE/tensorboard-$TENSORBOARD_VERSION"
    ensure_venv "$venv" "tensorboard==$TENSORBOARD_VERSION"
    export CLUSTERCOMM_TB_PYTHON="$venv/bin/python"
    export CLUSTERCOMM_TB="$venv/bin/tensorboard"
}

# ensure_pyclient: eclipse-zenoh (the version of the Rust side) and PettingZoo from PyPI,
# for the tests that seat a Python agent in a Rust team and run PettingZoo's API test over
# the bus, and for the PettingZoo host (`launcher up --env pettingzoo:...`); exports CLUSTERCOMM_PYCLIENT_PYTHON. The clustercomm package itself is used
# from python/ (PYTHONPATH), not installed.
ensure_pyclient() {
    local venv="$CLUSTERCOMM_CACHE/pyclient-zenoh-$ZENOH_PY_VERSION-pettingzoo-$PETTINGZOO_VERSION"
    ensure_venv "$venv" "eclipse-zenoh==$ZENOH_PY_VERSION" "pettingzoo==$PETTINGZOO_VERSION"
    export CLUSTERCOMM_PYCLIENT_PYTHON="$venv/bin/python"
}

ensure_rust() {
    command -v cargo >/dev/null || {
        log "error: cargo not found; install Rust with rustup (https://rustup.rs)"; return 1; }
}

setup_env() {
    ensure_rust
    ensure_torch
    export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$CLUSTERCOMM_CACHE/target}
}
