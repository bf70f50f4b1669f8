#!/usr/bin/env bash
# gRPC transitions/s from actor processes in other network namespaces over TLS, against the
# same processes on loopback without TLS, in one run (as root: it makes three namespaces joined
# by veth pairs and removes them at the end).
#
#   bench/tls_netns.sh [SECONDS] [BATCH]      (defaults: 10 s, 1024 transitions per batch)
#
# Two actors send as fast as the learner takes (saturated), then the rate is what the actors
# sent in SECONDS (each sink's close confirms the learner took all of it). Prints JSON lines.
set -euo pipefail
cd "$(dirname "$0")/.."
secs="${1:-10}"
batch="${2:-1024}"
[[ "$(id -u)" == 0 ]] || { echo "error: run as root (network namespaces)" >&2; exit 1; }
cargo build --release -q -p psqd-transport --features helper --bin psqd-transport-helper
cargo build --release -q -p psqd-coordinator --bin coordinator
bin="${CARGO_TARGET_DIR:-target}/release"
helper="$bin/psqd-transport-helper"
tmp="$(mktemp -d)"
n=$$
c="psqdb-c-$n"; a1="psqdb-a1-$n"; a2="psqdb-a2-$n"
cleanup() {
    pkill -P $$ 2>/dev/null || true
    for ns in "$c" "$a1" "$a2"; do ip netns del "$ns" 2>/dev/null || true; done
    rm -rf "$tmp"
}
trap cleanup EXIT
"$bin/coordinator" certs --out "$tmp/tls" --host 10.214.0.1 2>/dev/null
for ns in "$c" "$a1" "$a2"; do ip netns add "$ns"; ip -n "$ns" link set lo up; done
ip -n "$c" addr add 10.214.0.1/32 dev lo
i=0
for ns in "$a1" "$a2"; do
    i=$((i + 1))
    ip link add "pbc$i-$n" netns "$c" type veth peer name "pba$i-$n" netns "$ns"
    ip -n "$c" addr add "10.214.$i.1/24" dev "pbc$i-$n"; ip -n "$c" link set "pbc$i-$n" up
    ip -n "$ns" addr add "10.214.$i.2/24" dev "pba$i-$n"; ip -n "$ns" link set "pba$i-$n" up
    ip -n "$ns" route add 10.214.0.1/32 via "10.214.$i.1"
done

# One measurement: MODE, the learner's prefix and address, each actor's prefix, extra flags.
measure() {
    local mode="$1" lpre="$2" addr="$3" apre1="$4" apre2="$5" lflags="$6" aflags="$7"
    local run="b$n-$mode"
    # shellcheck disable=SC2086
    $lpre "$helper" learner --kind grpc --run "$run" --listen "$addr" --max-batch "$batch" $lflags \
        > /dev/null 2> "$tmp/learner.err" &
    local lpid=$!
    for _ in $(seq 100); do grep -q ready "$tmp/learner.err" && break; sleep 0.05; done
    local k=0 pids=()
    for pre in "$apre1" "$apre2"; do
        # shellcheck disable=SC2086
        $pre "$helper" actor --kind grpc --run "$run" --addr "$addr" --actor "$k" \
            --max-batch "$batch" --batch-size "$batch" --seconds "$secs" --stamp $aflags \
            > "$tmp/actor-$k.out" 2> "$tmp/actor-$k.err" &
        pids+=($!)
        k=$((k + 1))
    done
    for p in "${pids[@]}"; do
        wait "$p" || { echo "error: an actor of $mode failed:" >&2; cat "$tmp"/actor-*.err >&2; exit 1; }
    done
    kill "$lpid" 2>/dev/null || true
    wait "$lpid" 2>/dev/null || true
    python3 - "$mode" "$secs" "$batch" "$tmp/actor-0.out" "$tmp/actor-1.out" <<'PY'
import json, os, platform, sys
mode, secs, batch = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
total = sum(json.load(open(p))["transitions"] for p in sys.argv[4:6])
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.machine())
print(json.dumps({"bench": "tls_netns", "mode": mode, "actors": 2, "batch": batch,
                  "seconds": secs, "transitions_per_s": total / secs, "cpu": cpu,
                  "loadavg_1m": os.getloadavg()[0]}))
PY
}

measure loopback-plain "" 127.0.0.1:50999 "" "" "" ""
measure netns-tls "ip netns exec $c" 10.214.0.1:50999 "ip netns exec $a1" "ip netns exec $a2" \
    "--tls-cert $tmp/tls/server.pem --tls-key $tmp/tls/server.key" "--ca $tmp/tls/ca.pem"
measure loopback-tls "" 127.0.0.1:50998 "" "" \
    "--tls-cert $tmp/tls/server.pem --tls-key $tmp/tls/server.key" "--ca $tmp/tls/ca.pem"
measure netns-plain "ip netns exec $c" 10.214.0.1:50998 "ip netns exec $a1" "ip netns exec $a2" "" ""
