#!/usr/bin/env bash
# Several "hosts" on one machine, for running ClusterComm across hosts without the hosts:
# one network namespace per host, each with its own address on a private bridge (itself in
# a namespace of its own), so that links can be cut, restored, delayed and made lossy.
# Only addresses of these namespaces are configured; nothing outside them is touched.
# Needs root and iproute2 (`ip`; `tc` for netem).
#
#   deploy/netns.sh [-p PREFIX] [-s SUBNET] COMMAND [ARGS...]
#
#   up [N]             create PREFIX-br (a bridge) and N hosts PREFIX-h0 … PREFIX-h<N-1>
#                      (default 3); host i gets SUBNET.<i+1>/24 on its eth0
#   down               remove every namespace of PREFIX (also after a partial `up`)
#   list               the hosts of PREFIX with their addresses and link state
#   addr HOST          print HOST's address (HOST: h2 or 2)
#   exec HOST CMD...   run CMD inside HOST's namespace (exec: CMD keeps this pid)
#   cut HOST           pull HOST's cable: the switch-side end goes down, its packets are
#                      dropped, its sockets stay open (as when a cable or a switch fails)
#   restore HOST       plug it back in
#   netem HOST ARGS... tc netem on both ends of HOST's cable, e.g.
#                      `netem h2 delay 50ms 10ms loss 2%` (delay and loss each way);
#                      `netem h2 off` removes it. Needs the kernel's sch_netem.
#   demo [OPTIONS]     a short ClosedRooms run: env server on h0, one agent per host on
#                      h1 …, optionally cutting the last agent's link mid-run (see
#                      `demo --help`); brings the hosts up and down itself if needed
#   split [OPTIONS]    a run split over hosts behind a router: a zenoh router
#                      (`launcher router`) and the env server on h0, the agents spread
#                      over h1 … hH, every process a client of the router (see
#                      `split --help`); brings the hosts up and down itself if needed
#
#   PREFIX: namespace prefix, [A-Za-z0-9_-]{1,32} (default: $CC_NETNS_PREFIX or "cc")
#   SUBNET: the first three octets of a /24 inside 10.200.0.0/16 or 172.31.0.0/16
#           (default: $CC_NETNS_SUBNET or 10.200.0)
#
# Example (as root):
#   deploy/netns.sh up 3
#   deploy/netns.sh exec h0 env-server serve --env closedrooms --run r1 \
#       --listen tcp/10.200.0.1:7447 --train-steps 40000 --run-dir /tmp/r1 &
#   deploy/netns.sh exec h1 agent --run r1 --id 0 --connect tcp/10.200.0.1:7447 \
#       --listen tcp/10.200.0.2:7448 --run-dir /tmp/r1/agent-0 &
#   deploy/netns.sh exec h2 agent --run r1 --id 1 --connect tcp/10.200.0.1:7447 \
#       --listen tcp/10.200.0.3:7448 --run-dir /tmp/r1/agent-1 &
#   deploy/netns.sh cut h2; sleep 5; deploy/netns.sh restore h2
#   wait; deploy/netns.sh down

set -euo pipefail

PREFIX=${CC_NETNS_PREFIX:-cc}
SUBNET=${CC_NETNS_SUBNET:-10.200.0}

die() { printf 'netns.sh: %s\n' "$*" >&2; exit 2; }
say() { printf '[netns] %s\n' "$*" >&2; }

usage() { sed -n '2,/^$/{s/^# \{0,1\}//;p}' "$0" >&2; }

while getopts ':p:s:h' opt; do
    case $opt in
    p) PREFIX=$OPTARG ;;
    s) SUBNET=$OPTARG ;;
    h) usage; exit 0 ;;
    *) usage; exit 2 ;;
    esac
done
shift $((OPTIND - 1))

[[ $PREFIX =~ ^[A-Za-z0-9_-]{1,32}$ ]] || die "bad prefix '$PREFIX': [A-Za-z0-9_-]{1,32}"
[[ $SUBNET =~ ^(10\.200|172\.31)\.([0-9]{1,3})$ ]] && ((BASH_REMATCH[2] <= 255)) ||
    die "bad subnet '$SUBNET': the first three octets of a /24 in 10.200.0.0/16 or 172.31.0.0/16, e.g. 10.200.0"

BR=$PREFIX-br

need_root() {
    [ "$(id -u)" -eq 0 ] || die "needs root (network namespaces)"
    command -v ip >/dev/null || die "needs iproute2's ip"
}

# host NAME → its index: h2 → 2, 2 → 2, PREFIX-h2 → 2.
host_index() {
    local h=${1#"$PREFIX"-}
    h=${h#h}
    [[ $h =~ ^[0-9]{1,3}$ ]] && ((h < 250)) || die "bad host '$1': h<i> or <i>"
    echo $((10#$h))
}
host_ns() { echo "$PREFIX-h$(host_index "$1")"; }
host_addr() { echo "$SUBNET.$(($(host_index "$1") + 1))"; }

ns_exists() { ip netns list | awk '{print $1}' | grep -qx -- "$1"; }

hosts() { ip netns list | awk '{print $1}' | grep -E "^$PREFIX-h[0-9]+$" | sort -V || true; }

need_host() {
    local ns
    ns=$(host_ns "$1")
    ns_exists "$ns" || die "no host $ns (run \`$0 -p $PREFIX up\` first)"
    echo "$ns"
}

cmd_up() {
    need_root
    local n=${1:-3}
    [[ $n =~ ^[0-9]+$ ]] && ((n >= 1 && n <= 250)) || die "up N: 1 ≤ N ≤ 250"
    ns_exists "$BR" && die "$BR exists already: \`$0 -p $PREFIX down\` first"
    # A failed `up` leaves nothing behind.
    trap 'say "up failed; cleaning up"; cmd_down >/dev/null 2>&1 || true' ERR
    ip netns add "$BR"
    ip -n "$BR" link set lo up
    ip -n "$BR" link add br0 type bridge
    ip -n "$BR" link set br0 up
    local i ns
    for ((i = 0; i < n; i++)); do
        ns=$PREFIX-h$i
        ip netns add "$ns"
        ip -n "$ns" link set lo up
        ip link add eth0 netns "$ns" type veth peer name "h$i" netns "$BR"
        ip -n "$BR" link set "h$i" master br0
        ip -n "$BR" link set "h$i" up
        ip -n "$ns" addr add "$SUBNET.$((i + 1))/24" dev eth0
        ip -n "$ns" link set eth0 up
    done
    trap - ERR
    say "up: $n hosts on $SUBNET.0/24 behind $BR"
    cmd_list
}

cmd_down() {
    need_root
    local ns found=0
    for ns in $(hosts) "$BR"; do
        if ns_exists "$ns"; then
            ip netns del "$ns" && found=1
        fi
    done
    ((found)) && say "down: removed the namespaces of $PREFIX" || say "down: nothing of $PREFIX to remove"
}

cmd_list() {
    local ns i state
    for ns in $(hosts); do
        i=${ns##*-h}
        state=$(ip -n "$BR" -o link show "h$i" 2>/dev/null | grep -q 'state UP' && echo up || echo cut)
        printf '%s\t%s\t%s\n' "$ns" "$SUBNET.$((i + 1))" "$state"
    done
}

cmd_exec() {
    need_root
    [ $# -ge 2 ] || die "exec HOST CMD..."
    local ns
    ns=$(need_host "$1")
    shift
    exec ip netns exec "$ns" "$@"
}

cmd_cut() {
    need_root
    need_host "$1" >/dev/null
    ip -n "$BR" link set "h$(host_index "$1")" down
    say "cut: $(host_ns "$1") ($(host_addr "$1")) is off the bridge"
}

cmd_restore() {
    need_root
    need_host "$1" >/dev/null
    ip -n "$BR" link set "h$(host_index "$1")" up
    say "restore: $(host_ns "$1") ($(host_addr "$1")) is back on the bridge"
}

cmd_netem() {
    need_root
    [ $# -ge 2 ] || die "netem HOST off | netem HOST <netem args, e.g. delay 50ms loss 1%>"
    local ns i
    ns=$(need_host "$1")
    i=$(host_index "$1")
    shift
    command -v tc >/dev/null || die "needs iproute2's tc"
    if [ "$1" = off ]; then
        ip netns exec "$ns" tc qdisc del dev eth0 root 2>/dev/null || true
        ip netns exec "$BR" tc qdisc del dev "h$i" root 2>/dev/null || true
        say "netem: cleared on $ns"
        return
    fi
    local err
    if ! err=$(ip netns exec "$ns" tc qdisc replace dev eth0 root netem "$@" 2>&1); then
        case $err in
        *"kind is unknown"*) die "tc netem is not available: this kernel lacks sch_netem (modprobe sch_netem, or use cut/restore)" ;;
        *) die "tc netem $*: $err" ;;
        esac
    fi
    ip netns exec "$BR" tc qdisc replace dev "h$i" root netem "$@"
    say "netem: $ns ⇄ bridge: $*"
}

# Brings up N hosts unless they are up, and stops what a run started (and removes the
# hosts it brought up) on exit. Globals: the EXIT trap runs after the caller returned.
run_hosts() {
    DEMO_CREATED=0
    DEMO_PIDS=()
    if ! ns_exists "$BR"; then
        cmd_up "$1" >/dev/null
        DEMO_CREATED=1
    fi
    trap demo_cleanup EXIT
}

# Waits for the env server (pid $2) and then for the pids of DEMO_PIDS from index $3 on;
# prints the run's env-stats.json (under $4) and returns the first failure's status.
run_wait() {
    local what=$1 env_pid=$2 from=$3 out=$4 rc=0 p
    wait "$env_pid" || rc=$?
    say "$what: env server exited with $rc; env-stats: $out/run/env-stats.json"
    for p in "${DEMO_PIDS[@]:$from}"; do wait "$p" || rc=$?; done
    [ -f "$out/run/env-stats.json" ] && cat "$out/run/env-stats.json"
    return "$rc"
}

# Stops what demo started and removes the hosts it brought up.
demo_cleanup() {
    local p
    for p in "${DEMO_PIDS[@]}"; do kill "$p" 2>/dev/null || true; done
    wait 2>/dev/null || true
    if ((DEMO_CREATED)); then cmd_down >/dev/null 2>&1 || true; fi
}

# demo: a run across the hosts with the release (or given) binaries.
cmd_demo() {
    local bin_dir="" out="" train=40000 eval_eps=100 agents=2 cut_after="" cut_for=5 run=demo
    while [ $# -gt 0 ]; do
        case $1 in
        --bin-dir) bin_dir=$2; shift 2 ;;
        --out) out=$2; shift 2 ;;
        --train-steps) train=$2; shift 2 ;;
        --eval-episodes) eval_eps=$2; shift 2 ;;
        --agents) agents=$2; shift 2 ;;
        --cut-after) cut_after=$2; shift 2 ;;
        --cut-for) cut_for=$2; shift 2 ;;
        --run) run=$2; shift 2 ;;
        -h | --help)
            cat >&2 <<EOF
demo [--bin-dir DIR] [--out DIR] [--train-steps N] [--eval-episodes N] [--agents N]
     [--cut-after SECONDS [--cut-for SECONDS]] [--run ID]
  env-server on h0 (listens on tcp/$SUBNET.1:7447), agent k on h<k+1> (connects there,
  listens on its own address), all with deploy/zenoh-multihost.json5. --cut-after cuts
  the last agent's host that many seconds
  after the start, for --cut-for seconds (default 5). Logs and run folders go to --out
  (default: a new folder under /tmp). Binaries: --bin-dir, else \$CC_BIN_DIR, else the
  folder of env-server on PATH, else \${CARGO_TARGET_DIR:-target}/release.
EOF
            return 0 ;;
        *) die "demo: unknown option $1 (demo --help)" ;;
        esac
    done
    need_root
    [[ $agents =~ ^[0-9]+$ ]] && ((agents >= 1)) || die "demo: --agents N ≥ 1"
    bin_dir=$(find_bins "$bin_dir")
    [ -x "$bin_dir/env-server" ] && [ -x "$bin_dir/agent" ] ||
        die "demo: no env-server and agent in $bin_dir (cargo build --release -p env-server -p agent, or --bin-dir)"
    out=${out:-$(mktemp -d /tmp/cc-netns-demo.XXXXXX)}
    mkdir -p "$out"
    run_hosts $((agents + 1))
    local env_ep="tcp/$SUBNET.1:7447"
    local zcfg
    zcfg=$(cd "$(dirname "$0")" && pwd)/zenoh-multihost.json5
    [ -f "$zcfg" ] || die "demo: no $zcfg"
    say "demo: env server on $PREFIX-h0 at $env_ep; logs in $out"
    ip netns exec "$PREFIX-h0" "$bin_dir/env-server" serve --env closedrooms --run "$run" \
        --train-steps "$train" --eval-episodes "$eval_eps" \
        --zenoh-config "$zcfg" --listen "$env_ep" \
        --run-dir "$out/run" >"$out/env-server.log" 2>&1 &
    local env_pid=$!
    DEMO_PIDS+=("$env_pid")
    local k
    for ((k = 0; k < agents; k++)); do
        local h=$((k + 1))
        need_host "h$h" >/dev/null
        ip netns exec "$PREFIX-h$h" "$bin_dir/agent" --run "$run" --id "$k" \
            --zenoh-config "$zcfg" --connect "$env_ep" --listen "tcp/$SUBNET.$((h + 1)):7448" \
            --run-dir "$out/run/agent-$k" >"$out/agent-$k.log" 2>&1 &
        DEMO_PIDS+=("$!")
    done
    if [ -n "$cut_after" ]; then
        sleep "$cut_after"
        cmd_cut "h$agents"
        sleep "$cut_for"
        cmd_restore "h$agents"
    fi
    run_wait demo "$env_pid" 1 "$out"
}

# The folder of the binaries: the given one, else $CC_BIN_DIR, else env-server's on PATH,
# else the cargo target folder's release/.
find_bins() {
    local bin_dir=$1
    if [ -z "$bin_dir" ]; then
        if [ -n "${CC_BIN_DIR:-}" ]; then
            bin_dir=$CC_BIN_DIR
        elif command -v env-server >/dev/null; then
            bin_dir=$(dirname "$(command -v env-server)")
        else
            bin_dir=${CARGO_TARGET_DIR:-$(dirname "$0")/../target}/release
        fi
    fi
    (cd "$bin_dir" && pwd) || die "no folder $bin_dir"
}

# split: a run across hosts behind a router, every process a client of it.
cmd_split() {
    local bin_dir="" out="" train=200000 eval_eps=100 agents=4 nhosts=2 run=split
    local env=lbf copies=16 comm=cluster seed=0
    local -a agent_args=() env_opts=()
    while [ $# -gt 0 ]; do
        case $1 in
        --bin-dir) bin_dir=$2; shift 2 ;;
        --out) out=$2; shift 2 ;;
        --train-steps) train=$2; shift 2 ;;
        --eval-episodes) eval_eps=$2; shift 2 ;;
        --agents) agents=$2; shift 2 ;;
        --hosts) nhosts=$2; shift 2 ;;
        --env) env=$2; shift 2 ;;
        --env-opt) env_opts+=("$2"); shift 2 ;;
        --env-opt=*) env_opts+=("${1#--env-opt=}"); shift ;;
        --copies) copies=$2; shift 2 ;;
        --comm) comm=$2; shift 2 ;;
        --seed) seed=$2; shift 2 ;;
        --agent-arg) agent_args+=("$2"); shift 2 ;;
        --agent-arg=*) agent_args+=("${1#--agent-arg=}"); shift ;;
        --run) run=$2; shift 2 ;;
        -h | --help)
            cat >&2 <<EOF
split [--bin-dir DIR] [--out DIR] [--agents N] [--hosts H] [--env NAME] [--env-opt OPT]...
      [--copies B] [--train-steps N] [--eval-episodes N] [--comm MODE] [--seed S]
      [--agent-arg ARG]... [--run ID]
  A zenoh router (launcher router, with deploy/zenohd.json5's settings) listening on
  tcp/$SUBNET.1:7447 and the env server on h0; agent k on h<1 + k mod H>; every process a
  client of the router, so all traffic crosses it (and the agents' traffic the veth links).
  Defaults: 4 agents of lbf on 2 hosts, 16 copies, 200000 training steps, comm cluster.
  --env-opt passes an env option to the env server (e.g. --env-opt=--lbf-size=6),
  --agent-arg one to every agent (e.g. --agent-arg=--msg-encoder=set). Logs, the run
  folder and env-stats.json go to --out (default: a new folder under /tmp). Binaries
  (launcher, env-server, agent): --bin-dir, else \$CC_BIN_DIR, else PATH, else
  \${CARGO_TARGET_DIR:-target}/release.
EOF
            return 0 ;;
        *) die "split: unknown option $1 (split --help)" ;;
        esac
    done
    need_root
    [[ $agents =~ ^[0-9]+$ ]] && ((agents >= 1)) || die "split: --agents N ≥ 1"
    [[ $nhosts =~ ^[0-9]+$ ]] && ((nhosts >= 1)) || die "split: --hosts H ≥ 1"
    bin_dir=$(find_bins "$bin_dir")
    local b
    for b in launcher env-server agent; do
        [ -x "$bin_dir/$b" ] || die "split: no $b in $bin_dir (cargo build --release, or --bin-dir)"
    done
    out=${out:-$(mktemp -d /tmp/cc-netns-split.XXXXXX)}
    mkdir -p "$out"
    run_hosts $((nhosts + 1))
    local deploy router_ep
    deploy=$(cd "$(dirname "$0")" && pwd)
    router_ep="tcp/$SUBNET.1:7447"
    say "split: router and env server on $PREFIX-h0 ($router_ep), $agents agents on $nhosts hosts; logs in $out"
    ip netns exec "$PREFIX-h0" "$bin_dir/launcher" router --zenoh-config "$deploy/zenohd.json5" \
        --listen "$router_ep" >"$out/router.log" 2>&1 &
    DEMO_PIDS+=("$!")
    # Clients give up when nothing listens at their endpoint: wait for the router's word.
    local i
    for ((i = 0; i < 100; i++)); do
        grep -q "listening on" "$out/router.log" 2>/dev/null && break
        kill -0 "${DEMO_PIDS[0]}" 2>/dev/null ||
            die "split: the router exited: $(tail -3 "$out/router.log")"
        sleep 0.1
    done
    ((i < 100)) || die "split: the router did not start within 10 s: $(tail -3 "$out/router.log")"
    local client=(--zenoh-config "$deploy/zenoh-multihost.json5" --mode client --connect "$router_ep")
    ip netns exec "$PREFIX-h0" "$bin_dir/env-server" serve --env "$env" --agents "$agents" \
        ${env_opts[@]+"${env_opts[@]}"} --run "$run" --copies "$copies" --seed "$seed" --comm "$comm" \
        --train-steps "$train" --eval-episodes "$eval_eps" "${client[@]}" \
        --run-dir "$out/run" >"$out/env-server.log" 2>&1 &
    local env_pid=$!
    DEMO_PIDS+=("$env_pid")
    local k h
    for ((k = 0; k < agents; k++)); do
        h=$((1 + k % nhosts))
        need_host "h$h" >/dev/null
        ip netns exec "$PREFIX-h$h" "$bin_dir/agent" --run "$run" --id "$k" --comm "$comm" \
            --seed "$seed" "${client[@]}" ${agent_args[@]+"${agent_args[@]}"} \
            --run-dir "$out/run/agent-$k" >"$out/agent-$k.log" 2>&1 &
        DEMO_PIDS+=("$!")
    done
    local rc=0
    run_wait split "$env_pid" 2 "$out" || rc=$?
    # The router's CPU time over the run (it has no report of its own): utime + stime.
    local router_pid=${DEMO_PIDS[0]} ticks
    ticks=$(getconf CLK_TCK)
    if [ -r "/proc/$router_pid/stat" ]; then
        awk -v t="$ticks" '{ printf "{\"router_cpu_seconds\": %.3f}\n", ($14 + $15) / t }' \
            "/proc/$router_pid/stat" | tee "$out/router-cpu.json"
    fi
    return "$rc"
}

cmd=${1:-}
[ -n "$cmd" ] || { usage; exit 2; }
shift
case $cmd in
up) cmd_up "$@" ;;
down) cmd_down ;;
list) cmd_list ;;
addr) [ $# -eq 1 ] || die "addr HOST"; host_addr "$1" ;;
exec) cmd_exec "$@" ;;
cut) [ $# -eq 1 ] || die "cut HOST"; cmd_cut "$1" ;;
restore) [ $# -eq 1 ] || die "restore HOST"; cmd_restore "$1" ;;
netem) cmd_netem "$@" ;;
demo) cmd_demo "$@" ;;
split) cmd_split "$@" ;;
help | -h | --help) usage ;;
*) usage; die "unknown command $cmd" ;;
esac
