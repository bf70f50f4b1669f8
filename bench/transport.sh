#!/usr/bin/env bash
# Transport benchmarks: shared memory vs gRPC side by side, one JSON line per
# measurement, then the same as a Markdown table for BENCHMARKS.md.
#
#   bench/transport.sh [FILTER]        e.g. `bench/transport.sh weights`, `... wake_floor`
#
# Writes bench/transport-results.jsonl. Set CARGO_TARGET_DIR as you build; run it on a quiet
# machine (the JSON lines carry the 1-minute load average so noisy runs are recognisable).
# PSQD_BENCH_PROFILE picks the cargo profile (default `bench`; `release` reuses a release build).
set -euo pipefail
cd "$(dirname "$0")/.."
out=bench/transport-results.jsonl
cargo bench --profile "${PSQD_BENCH_PROFILE:-bench}" -p psqd-transport --bench transport -- "${1:-}" | tee "$out"
# The machine's own floor for a woken receiver (no framework), 1 and 4 senders: context for
# the shared-memory latency rows. Needs a C compiler; skipped without one.
if [[ -z "${1:-}" || "wake_floor" == *"${1}"* ]] && command -v cc >/dev/null; then
    floor="${CARGO_TARGET_DIR:-target}/wake_floor"
    cc -O2 bench/wake_floor.c -o "$floor" -lm
    for senders in 1 4; do "$floor" "$senders"; done | tee -a "$out"
fi
python3 - "$out" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
lat = lambda d: "—" if not d else f"{d['p50']:.0f} / {d['p99']:.0f}"
print("\n| transitions | actors | mode | batch | transitions/s | batch latency p50 / p99 (µs) | alone: share, p50 / p99 (µs) | load |")
print("|---|---|---|---|---|---|---|---|")
for d in rows:
    if d["bench"] == "transitions":
        alone = f"{d['alone_share']:.0%}, {lat(d['alone_batch_latency_us'])}"
        print(f"| {d['transport']} | {d['actors']} | {d['mode']} | {d['batch']} | "
              f"{d['transitions_per_s'] / 1e6:.2f} M | {lat(d['batch_latency_us'])} | {alone} | {d['loadavg_1m']} |")
print("\n| shm data path, one thread | batch | transitions/s | round trip p50 / p99 (µs) | load |")
print("|---|---|---|---|---|")
for d in rows:
    if d["bench"] == "shm_path":
        print(f"| shm | {d['batch']} | {d['transitions_per_s'] / 1e6:.2f} M | "
              f"{lat(d['batch_latency_us'])} | {d['loadavg_1m']} |")
print("\n| wake-up floor (C, no framework) | senders | 4 KB batch latency p50 / p99 (µs) |")
print("|---|---|---|")
for d in rows:
    if d["bench"] == "wake_floor":
        print(f"| {d['wake']} | {d['senders']} | {lat(d['latency_us'])} |")
print("\n| weights | bytes | subscribers | received | latency p50 / p99 (µs) | first version, worst (µs) | load |")
print("|---|---|---|---|---|---|---|")
for d in rows:
    if d["bench"] == "weights":
        print(f"| {d['transport']} | {d['bytes']:,} | {d['subscribers']} | "
              f"{d['received']}/{d['published'] * d['subscribers']} | {lat(d['latency_us'])} | "
              f"{d.get('first_version_max_us') or 0:.0f} | {d['loadavg_1m']} |")
PY
