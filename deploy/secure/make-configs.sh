#!/usr/bin/env bash
# Makes everything a secured ClusterComm deployment needs, in one folder:
#
#   ca.pem ca.key         a certificate authority (keep ca.key off the hosts; tls only)
#   server.pem server.key the env server's TLS certificate, for every --host (tls only)
#   passwords.txt         the env server's user/password dictionary (agent-<k>, observer)
#   zenohd.json5          (--router zenohd) the router's config, with the access rules
#   env-server.json5      zenoh config of the env server: a router that listens on TLS
#                         (or TCP) only, checks the dictionary, and applies the access
#                         control list
#   agent-<k>.json5       zenoh config of agent k: a client that connects with its own
#                         user/password
#   observer.json5        a client that may subscribe and query but never publish (for
#                         monitoring and for the tests)
#
#   deploy/secure/make-configs.sh --agents N --host HOST [--host HOST2 ...]
#                                 [--run RUN] [--port 7447] [--listen-ip 0.0.0.0]
#                                 [--out DIR] [--days 30] [--transport tls|tcp]
#                                 [--paths-in DIR] [--router env-server|zenohd]
#
#   --agents N   agents 0 … N-1 get a user each
#   --host HOST  a name or IP address the agents use to reach the env server (it goes
#                into the certificate; the first one into the agents' connect endpoint)
#   --run RUN    the run id the access rules name (default "*": any run)
#   --port       TLS port of the env server (default 7447)
#   --listen-ip  the address the env server listens on (default 0.0.0.0)
#   --out DIR    output folder (default ./cc-secure); an existing CA and existing
#                passwords in it are reused, so re-running adds agents without
#                invalidating the others
#   --transport  tls (default): encrypted links, the server authenticated by its
#                certificate. tcp: the same users and access rules without encryption,
#                for a network that is encrypted below zenoh (WireGuard, a VPN).
#                Read deploy/README.md first: zenoh 1.10.2's TLS link is unsound under
#                two-way traffic (eclipse-zenoh/zenoh#2557).
#   --paths-in DIR  the folder the files will be read from on the hosts (it goes into
#                the configs; default: --out), e.g. /etc/clustercomm
#   --router     env-server (default): the env server is the router. zenohd: a separate
#                `zenohd -c zenohd.json5` is (on --host), and the env server becomes a
#                client with a user of its own ("env-server") confined to its keys
#
# The access control list (default deny) lets agent k publish only on its own keys
# (cc/<run>/{act,msg,latent,centroids,status}/k and cc/<run>/stats/train/k), declare
# only its own liveliness token (cc/<run>/alive/agent/k), subscribe only to its own
# observations, the others' messages and the control topic (not the episode stats, which
# are the launcher's), and query only the run info. A session that
# does not authenticate cannot open a session at all. Needs openssl.
#
# Start the run with
#   env-server serve --zenoh-config DIR/env-server.json5 --run RUN ...
#   agent --zenoh-config DIR/agent-<k>.json5 --run RUN --id <k> ...
# (the files carry mode, endpoints, TLS and credentials; no --connect/--listen needed).

set -euo pipefail

die() { printf 'make-configs.sh: %s\n' "$*" >&2; exit 2; }

agents="" run="*" port=7447 listen_ip=0.0.0.0 out=./cc-secure days=30 transport=tls paths_in="" router=env-server
hosts=()
while [ $# -gt 0 ]; do
    case $1 in
    --agents) agents=$2; shift 2 ;;
    --host) hosts+=("$2"); shift 2 ;;
    --run) run=$2; shift 2 ;;
    --port) port=$2; shift 2 ;;
    --listen-ip) listen_ip=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --days) days=$2; shift 2 ;;
    --transport) transport=$2; shift 2 ;;
    --paths-in) paths_in=$2; shift 2 ;;
    --router) router=$2; shift 2 ;;
    -h | --help) sed -n '2,/^$/{s/^# \{0,1\}//;p}' "$0"; exit 0 ;;
    *) die "unknown option $1 (--help)" ;;
    esac
done
[[ $transport == tls || $transport == tcp ]] || die "--transport tls or tcp"
[[ $router == env-server || $router == zenohd ]] || die "--router env-server or zenohd"
command -v openssl >/dev/null || die "needs the openssl command"
[[ $agents =~ ^[0-9]+$ ]] && ((agents >= 1 && agents <= 1000)) || die "--agents N, 1 ≤ N ≤ 1000"
[ ${#hosts[@]} -ge 1 ] || die "--host HOST: how the agents reach the env server"
[[ $run == "*" || $run =~ ^[A-Za-z0-9_-]{1,64}$ ]] || die "--run: 1-64 characters from A-Z a-z 0-9 _ -, or *"
[[ $port =~ ^[0-9]+$ ]] && ((port >= 1 && port <= 65535)) || die "--port: 1-65535"
[[ $days =~ ^[0-9]+$ ]] && ((days >= 1)) || die "--days: at least 1"

is_ip() { [[ $1 =~ ^[0-9]+\.[0-9]+\.[0-9]+\.[0-9]+$ || $1 == *:* ]]; }
for h in "${hosts[@]}" "$listen_ip"; do
    [[ $h =~ ^[A-Za-z0-9.:_-]+$ ]] || die "bad host or address '$h'"
done

mkdir -p "$out"
out=$(cd "$out" && pwd)
paths_in=${paths_in:-$out}
[[ $paths_in == /* && $paths_in =~ ^[A-Za-z0-9._/-]+$ ]] || die "--paths-in: an absolute path of [A-Za-z0-9._/-]"
umask 077

# --- certificates ---------------------------------------------------------------
make_certs() {
if [ ! -f "$out/ca.pem" ] || [ ! -f "$out/ca.key" ]; then
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
        -keyout "$out/ca.key" -out "$out/ca.pem" -days "$days" \
        -subj "/CN=ClusterComm CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi
san=""
for h in "${hosts[@]}"; do
    if is_ip "$h"; then san+="IP:$h,"; else san+="DNS:$h,"; fi
done
san=${san%,}
openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
    -keyout "$out/server.key" -out "$out/server.csr" -subj "/CN=${hosts[0]}" 2>/dev/null
printf '%s\n' "basicConstraints=critical,CA:FALSE" \
    "keyUsage=critical,digitalSignature,keyEncipherment" \
    "extendedKeyUsage=serverAuth" "subjectAltName=$san" >"$out/server.ext"
openssl x509 -req -in "$out/server.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -CAcreateserial -out "$out/server.pem" -days "$days" -extfile "$out/server.ext" 2>/dev/null
rm -f "$out/server.csr" "$out/server.ext" "$out/ca.srl"
chmod 644 "$out/ca.pem" "$out/server.pem"
}
[ "$transport" = tls ] && make_certs

# --- users ----------------------------------------------------------------------
declare -A pw=()
if [ -f "$out/passwords.txt" ]; then
    while IFS=: read -r u p; do
        [ -n "$u" ] && pw[$u]=$p
    done <"$out/passwords.txt"
fi
users=(observer)
[ "$router" = zenohd ] && users+=(env-server)
for ((k = 0; k < agents; k++)); do users+=("agent-$k"); done
: >"$out/passwords.txt"
for u in "${users[@]}"; do
    [ -n "${pw[$u]:-}" ] || pw[$u]=$(openssl rand -hex 16)
    printf '%s:%s\n' "$u" "${pw[$u]}" >>"$out/passwords.txt"
done

# --- zenoh configurations ---------------------------------------------------------
r="cc/$run"
q() { printf '"%s"' "$1"; }
at=$paths_in
connect_host=${hosts[0]}
[[ $connect_host == *:* ]] && connect_host="[$connect_host]"
listen_host=$listen_ip
[[ $listen_host == *:* ]] && listen_host="[$listen_host]"
# Give up on a silent peer after 5 s, and never stall a publisher more than 1 s on a dead
# link (see deploy/zenoh-multihost.json5).
tx='tx: { lease: 5000, keep_alive: 4, queue: { congestion_control: { block: { wait_before_close: 1000000 } } } },'
if [ "$transport" = tls ]; then
    server_link="protocols: [\"tls\"],
      tls: {
        listen_certificate: $(q "$at/server.pem"),
        listen_private_key: $(q "$at/server.key"),
      },"
    client_link="protocols: [\"tls\"],
      tls: { root_ca_certificate: $(q "$at/ca.pem") },"
else
    server_link='protocols: ["tcp"],'
    client_link='protocols: ["tcp"],'
fi

router_config() {
    local what=$1
    cat <<END
// $what of a secured ClusterComm deployment (made by deploy/secure/make-configs.sh).
// A router: every other process is a client of it, so all traffic passes its access control.
{
  mode: "router",
  listen: { endpoints: ["$transport/$listen_host:$port"] },
  connect: { endpoints: [] },
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
  transport: {
    link: {
      $tx
      $server_link
    },
    auth: { usrpwd: { dictionary_file: $(q "$at/passwords.txt") } },
  },
  access_control: {
    enabled: true,
    default_permission: "deny",
    rules: [
      { id: "to-clients", permission: "allow", flows: ["egress"],
        messages: ["put", "delete", "declare_subscriber", "query", "declare_queryable",
                   "reply", "liveliness_token", "declare_liveliness_subscriber",
                   "liveliness_query"],
        key_exprs: ["$r/**"] },
      { id: "observe", permission: "allow", flows: ["ingress"],
        messages: ["declare_subscriber", "query", "declare_liveliness_subscriber",
                   "liveliness_query"],
        key_exprs: ["$r/**"] },
END
    if [ "$router" = zenohd ]; then
        cat <<END
      { id: "env-publish", permission: "allow", flows: ["ingress"], messages: ["put"],
        key_exprs: ["$r/obs/*", "$r/stats/episodes", "$r/stats/env", "$r/control"] },
      { id: "env-listen", permission: "allow", flows: ["ingress"],
        messages: ["declare_subscriber"], key_exprs: ["$r/act/*", "$r/status/*"] },
      { id: "env-serve", permission: "allow", flows: ["ingress"],
        messages: ["declare_queryable", "reply"], key_exprs: ["$r/info"] },
      { id: "env-alive", permission: "allow", flows: ["ingress"],
        messages: ["liveliness_token"], key_exprs: ["$r/alive/env"] },
END
    fi
    for ((k = 0; k < agents; k++)); do
        cat <<END
      { id: "agent-$k-publish", permission: "allow", flows: ["ingress"], messages: ["put"],
        key_exprs: ["$r/act/$k", "$r/msg/$k", "$r/latent/$k", "$r/centroids/$k",
                    "$r/status/$k", "$r/stats/train/$k"] },
      { id: "agent-$k-listen", permission: "allow", flows: ["ingress"],
        messages: ["declare_subscriber"],
        key_exprs: ["$r/obs/$k", "$r/msg/*", "$r/latent/*", "$r/centroids/*",
                    "$r/control"] },
      { id: "agent-$k-alive", permission: "allow", flows: ["ingress"],
        messages: ["liveliness_token"], key_exprs: ["$r/alive/agent/$k"] },
END
    done
    cat <<END
      { id: "agent-common", permission: "allow", flows: ["ingress"],
        messages: ["query", "declare_liveliness_subscriber", "liveliness_query"],
        key_exprs: ["$r/info", "$r/alive/**"] },
    ],
    subjects: [
      { id: "observer", usernames: ["observer"] },
END
    [ "$router" = zenohd ] && printf '      { id: "env-server", usernames: ["env-server"] },\n'
    for ((k = 0; k < agents; k++)); do
        printf '      { id: "agent-%d", usernames: ["agent-%d"] },\n' "$k" "$k"
    done
    cat <<END
    ],
    policies: [
      { id: "observer", subjects: ["observer"], rules: ["to-clients", "observe"] },
END
    [ "$router" = zenohd ] && printf '      { id: "env-server", subjects: ["env-server"],\n        rules: ["to-clients", "env-publish", "env-listen", "env-serve", "env-alive", "agent-common"] },\n'
    for ((k = 0; k < agents; k++)); do
        printf '      { id: "agent-%d", subjects: ["agent-%d"],\n' "$k" "$k"
        printf '        rules: ["to-clients", "agent-%d-publish", "agent-%d-listen", "agent-%d-alive", "agent-common"] },\n' "$k" "$k" "$k"
    done
    cat <<END
    ],
  },
}
END
}

client_config() {
    local user=$1
    cat <<END
// $user of a secured ClusterComm deployment (made by deploy/secure/make-configs.sh).
{
  mode: "client",
  connect: { endpoints: ["$transport/$connect_host:$port"] },
  listen: { endpoints: [] },
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
  transport: {
    link: {
      $tx
      $client_link
    },
    auth: { usrpwd: { user: $(q "$user"), password: $(q "${pw[$user]}") } },
  },
}
END
}
if [ "$router" = zenohd ]; then
    router_config zenohd >"$out/zenohd.json5"
    client_config env-server >"$out/env-server.json5"
else
    router_config "The env server" >"$out/env-server.json5"
fi
client_config observer >"$out/observer.json5"
for ((k = 0; k < agents; k++)); do
    client_config "agent-$k" >"$out/agent-$k.json5"
done

run_shown=$run
[ "$run" = "*" ] && run_shown="<run>"
{
    printf 'made in %s (%s):\n' "$out" "$transport"
    [ "$router" = zenohd ] && printf '  router:     zenohd -c %s/zenohd.json5\n' "$at"
    printf '  env server: env-server serve --zenoh-config %s/env-server.json5 --run %s ...\n' "$at" "$run_shown"
    printf '  agent k:    agent --zenoh-config %s/agent-<k>.json5 --run %s --id <k> ...\n' "$at" "$run_shown"
    ca=""
    [ "$transport" = tls ] && ca="ca.pem "
    if [ "$router" = zenohd ]; then
        [ "$transport" = tls ] && srv="server.pem server.key " || srv=""
        printf '  router host:     %spasswords.txt zenohd.json5\n' "$srv"
        printf '  env server host: %senv-server.json5\n' "$ca"
    elif [ "$transport" = tls ]; then
        printf '  env server host: server.pem server.key passwords.txt env-server.json5\n'
    else
        printf '  env server host: passwords.txt env-server.json5\n'
    fi
    printf '  agent k host:    %sagent-<k>.json5\n' "$ca"
    [ "$transport" = tls ] && printf '  ca.key stays off every host\n'
    printf '  (into %s on each host)\n' "$at"
} >&2
