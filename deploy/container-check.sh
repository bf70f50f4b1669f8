#!/usr/bin/env bash
# deploy/container-check.sh: build the psqd image with podman from binaries built beforehand,
# then run a small run over TLS in containers: the coordinator and its learner in one
# container, two actors in two others, on one internal podman network. deploy/README.md
# describes the steps and their output.
#
#   deploy/container-check.sh [--kube-play] [--set KEY=VALUE]... [BIN_DIR]
#
# BIN_DIR holds coordinator, learner and actor (default: $PSQD_BIN_SRC, else target/release).
# They must run on Debian 12 (glibc 2.36). Run as root. Needs podman, runc, and netavark with
# aardvark-dns (the network's DNS), and debootstrap when the base image is not there yet.
# Nothing is reached but a Debian mirror (by debootstrap); no container registry.
#
#   --kube-play      then also run deploy/k8s/psqd.yaml with `podman kube play`: first as it
#                    is, then a copy adapted to what podman can play (needs catatonit)
#   --set KEY=VALUE  another `coordinator up --set` for the run (after the small budgets)
#
# Environment (all optional):
#   PSQD_BASE_IMAGE       the runtime base image; made with debootstrap when absent
#                         (default localhost/debian:bookworm-minbase)
#   PSQD_DEBIAN_MIRROR    debootstrap's mirror (default: the first Debian mirror named in
#                         /etc/apt/sources.list*, else http://deb.debian.org/debian)
#   PSQD_CHECK_WORK       where certificates, the run directory and the podman config go
#                         (default: a new /tmp/psqd-container-check.XXXXXX); kept at the end
#   PSQD_CHECK_TIMEOUT_S  how long each run may take (default 900)
#
# Exit status 0 only when every run completed (its summary.json says "completed": true) and
# every container that should exit exited 0. A missing tool fails the check; nothing is
# skipped.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo=$(cd "$here/.." && pwd)

kube_play=false
extra_sets=()
bin_src=${PSQD_BIN_SRC:-$repo/target/release}
while (($#)); do
    case $1 in
        --kube-play) kube_play=true ;;
        --set)
            (($# >= 2)) || {
                echo "container-check: --set needs KEY=VALUE" >&2
                exit 2
            }
            extra_sets+=(--set "$2")
            shift
            ;;
        -h | --help)
            sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d; s/^# \{0,1\}//'
            exit 0
            ;;
        -*)
            echo "container-check: unknown option $1 (see --help)" >&2
            exit 2
            ;;
        *) bin_src=$1 ;;
    esac
    shift
done

base_image=${PSQD_BASE_IMAGE:-localhost/debian:bookworm-minbase}
timeout_s=${PSQD_CHECK_TIMEOUT_S:-900}
prefix=psqd-check
net=$prefix
coord=$prefix-coordinator
actors=("$prefix-actor-1" "$prefix-actor-2")
# What `podman kube play` makes of the manifests (see kube_play_step): pods with the
# manifests' label, volumes for the ConfigMap, the Secrets, the claim and the emptyDir.
kube_label=app.kubernetes.io/name=psqd
kube_volumes=(psqd-config psqd-tls psqd-token run-psqd-0 tmp)
kube_secrets=(psqd-tls psqd-token)
kube_network=podman-default-kube-network
made_kube_network=false

say() { printf '\n== %s\n' "$*"; }
fail() {
    printf '\ncontainer-check: FAILED: %s\n' "$*" >&2
    exit 1
}
need() {
    command -v "$1" >/dev/null 2>&1 ||
        fail "$1 is not installed (apt-get install ${2:-$1}); this check needs it and never skips"
}
elapsed() { echo $(($(date +%s) - $1)); }

# ------------------------------------------------------------------------------------------
say "preflight"
[[ $(id -u) == 0 ]] || fail "run as root: rootful podman (networks, secrets) and debootstrap"
need podman
need runc
for b in coordinator learner actor; do
    [[ -x $bin_src/$b ]] || fail "$bin_src/$b is not an executable (give BIN_DIR, see --help)"
done
version=$("$bin_src/coordinator" --version | awk '{print $2}')
[[ -n $version ]] || fail "$bin_src/coordinator --version printed no version"
image=localhost/psqd:$version
work=${PSQD_CHECK_WORK:-$(mktemp -d /tmp/psqd-container-check.XXXXXX)}
mkdir -p "$work"
chmod 0700 "$work"
started=$(date +%s)

# One podman configuration for every call here, `podman kube play` included (it takes no
# --ulimit): runc, because crun refuses a host with both cgroup v1 and v2 hierarchies
# mounted; cgroupfs and a file for events, because no systemd or journald is needed; and
# open-file and process limits a container may be given on any host (podman's own default
# open-file limit can exceed the host's hard limit, and runc then fails to start anything).
cat >"$work/containers.conf" <<'EOF'
[containers]
default_ulimits = ["nofile=1024:1024", "nproc=1024:1024"]

[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
EOF
export CONTAINERS_CONF=$work/containers.conf

echo "$(podman --version); $(runc --version | head -n 1)"
podman info --format 'runtime {{.Host.OCIRuntime.Name}}, cgroups {{.Host.CgroupsVersion}} ({{.Host.CgroupManager}}), network backend {{.Host.NetworkBackend}}, events {{.Host.EventLogger}}' || true
echo "binaries: $bin_src (version $version)"
echo "image: $image, base: $base_image"
echo "work directory: $work (CONTAINERS_CONF=$CONTAINERS_CONF)"

kube_pods_rm() {
    local p
    for p in $(podman pod ps -q --filter "label=$kube_label" 2>/dev/null); do
        podman pod rm -f -t 5 "$p" >/dev/null 2>&1 || true
    done
}
cleanup() {
    local x
    for x in "${actors[@]}" "$coord"; do
        podman rm -f -t 5 "$x" >/dev/null 2>&1 || true
    done
    if $kube_play; then
        kube_pods_rm
        for x in "${kube_volumes[@]}"; do
            podman volume rm -f "$x" >/dev/null 2>&1 || true
        done
        for x in "${kube_secrets[@]}"; do
            podman secret rm "$x" >/dev/null 2>&1 || true
        done
        if $made_kube_network; then
            podman network rm -f "$kube_network" >/dev/null 2>&1 || true
        fi
    fi
    podman network rm -f "$net" >/dev/null 2>&1 || true
    for x in ca server-pem server-key token; do
        podman secret rm "$prefix-$x" >/dev/null 2>&1 || true
    done
}
# The kube step uses the names the manifests give; it does not remove what it did not make.
if $kube_play; then
    need catatonit # podman builds the pods' pause image from it
    [[ -z $(podman pod ps -q --filter "label=$kube_label") ]] ||
        fail "pods labelled $kube_label exist already; remove them first"
    for x in "${kube_volumes[@]}"; do
        ! podman volume exists "$x" || fail "a volume $x exists already; remove it first"
    done
    for x in "${kube_secrets[@]}"; do
        ! podman secret inspect "$x" >/dev/null 2>&1 || fail "a secret $x exists already; remove it first"
    done
    podman network exists "$kube_network" || made_kube_network=true
fi
# A previous check's leftovers (this script's own names) go first.
cleanup
trap cleanup EXIT

# ------------------------------------------------------------------------------------------
say "base image $base_image"
if podman image exists "$base_image"; then
    echo "present"
else
    need debootstrap
    mirror=${PSQD_DEBIAN_MIRROR:-}
    if [[ -z $mirror ]]; then
        mirror=$(cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list \
            /etc/apt/sources.list.d/*.sources 2>/dev/null | grep -v '^[[:space:]]*#' |
            grep -oE 'https?://[^ ]+/debian/?( |$)' | head -n 1 | tr -d ' ' || true)
        mirror=${mirror%/}
    fi
    mirror=${mirror:-http://deb.debian.org/debian}
    t=$(date +%s)
    echo "debootstrap --variant=minbase bookworm $work/rootfs $mirror"
    rootfs=$work/rootfs
    rm -rf "$rootfs"
    debootstrap --variant=minbase bookworm "$rootfs" "$mirror" >"$work/debootstrap.log" 2>&1 ||
        {
            tail -n 20 "$work/debootstrap.log" >&2
            fail "debootstrap failed (log: $work/debootstrap.log)"
        }
    # Left out, as in Debian's slim image: the package lists and the downloaded packages.
    # The container engine provides resolv.conf and hostname.
    rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/archives/*.deb \
        "$rootfs"/var/cache/apt/*.bin
    : >"$rootfs/etc/resolv.conf"
    : >"$rootfs/etc/hostname"
    tar --numeric-owner -C "$rootfs" -c . |
        podman import --change 'CMD ["/bin/bash"]' - "$base_image" >/dev/null
    rm -rf "$rootfs"
    echo "imported in $(elapsed "$t")s: $(podman image inspect -f '{{.Size}}' "$base_image") bytes"
fi

# ------------------------------------------------------------------------------------------
say "image $image from $bin_src"
# The named context `build` takes the place of the Containerfile's build stage: its out/
# holds the binaries, as the stage's /out would. Stripped copies: the image needs no debug
# information.
stage=$work/binaries
rm -rf "$stage"
mkdir -p "$stage/out"
for b in coordinator learner actor; do
    if command -v strip >/dev/null 2>&1; then
        strip -o "$stage/out/$b" "$bin_src/$b"
    else
        cp "$bin_src/$b" "$stage/out/$b"
    fi
done
ls -l "$stage/out"
t=$(date +%s)
podman build -f "$repo/deploy/Containerfile" \
    --ignorefile "$repo/deploy/Containerfile.dockerignore" \
    --build-arg RUNTIME_IMAGE="$base_image" --build-context build="$stage" \
    -t "$image" "$repo"
echo "built in $(elapsed "$t")s"
podman image inspect -f 'user {{.Config.User}}, env {{.Config.Env}}, workdir {{.Config.WorkingDir}}, ports {{.Config.ExposedPorts}}' "$image"
podman run --rm "$image" sh -c 'echo "runs as $(id -u):$(id -g)"; coordinator --version; actor --version'

# ------------------------------------------------------------------------------------------
say "certificates, token and podman secrets"
# Actors dial the coordinator as psqd-coordinator and the learner as psqd-learner (the
# run's learner_advertise): network aliases of the coordinator's container, as the Services
# are in Kubernetes. The certificate names both.
certs=$work/certs
rm -rf "$certs"
"$bin_src/coordinator" certs --out "$certs" --host psqd-coordinator --host psqd-learner
"$bin_src/coordinator" token --out "$certs/token"
ls -l "$certs"
# Podman secrets, mounted into each container read-only, mode 0400, owned by the image's
# user (10001): nothing on the host has to belong to 10001, and each container gets only
# the files it needs (an actor gets the CA and the token, never the server key).
podman secret create "$prefix-ca" "$certs/ca.pem" >/dev/null
podman secret create "$prefix-server-pem" "$certs/server.pem" >/dev/null
podman secret create "$prefix-server-key" "$certs/server.key" >/dev/null
podman secret create "$prefix-token" "$certs/token" >/dev/null
podman secret ls --format '{{.Name}}' | grep "^$prefix-" | tr '\n' ' '
echo
secret() { echo "$prefix-$1,type=mount,target=$2,uid=10001,gid=10001,mode=0400"; }

# ------------------------------------------------------------------------------------------
say "network $net"
# Internal: no route out of it. Its DNS resolves the containers' names and aliases.
podman network create --internal "$net" >/dev/null
podman network inspect "$net" --format '{{.Name}}: {{range .Subnets}}{{.Subnet}}{{end}}, internal {{.Internal}}, dns {{.DNSEnabled}}'
[[ $(podman network inspect "$net" --format '{{.DNSEnabled}}') == true ]] ||
    fail "network $net has no DNS, so actors cannot find psqd-coordinator (apt-get install netavark aardvark-dns iptables)"

# The run configuration: run.toml of the ConfigMap psqd-config in deploy/k8s/psqd.yaml as it
# is (TLS files under /etc/psqd/tls, the token at /etc/psqd/token/token, actors = 0), with
# small budgets given by --set.
mkdir -p "$work/config"
awk '/^  run\.toml: \|$/ {on = 1; next}
     on && /^    / {print substr($0, 5); next}
     on && /^[[:space:]]*$/ {print ""; next}
     on {exit}' "$repo/deploy/k8s/psqd.yaml" >"$work/config/run.toml"
grep -q '^transport = "grpc"' "$work/config/run.toml" ||
    fail "no run.toml with transport = \"grpc\" in deploy/k8s/psqd.yaml (ConfigMap psqd-config)"
sets=(
    --set budgets.warmup_episodes=2
    --set budgets.pretrain_env_steps=3000
    --set budgets.adapt_env_steps=1000
    --set eval.random_starts=2
    --set supervision.checkpoint_every_s=10
    "${extra_sets[@]}"
)
echo "run.toml from deploy/k8s/psqd.yaml, with ${sets[*]}"
# The run directory's volume, like the StatefulSet's claim: /var/lib/psqd, the user's own.
vol=$work/var-lib-psqd
rm -rf "$vol"
install -d -o 10001 -g 10001 -m 0700 "$vol"

# As the manifests ask: a non-root user, a read-only root file system with its own /tmp, no
# capabilities, no privilege escalation.
hardening=(--user 10001:10001 --read-only --tmpfs "/tmp:rw,size=64m" --cap-drop ALL
    --security-opt no-new-privileges)

# ------------------------------------------------------------------------------------------
say "coordinator and learner: container $coord"
podman run -d --name "$coord" "${hardening[@]}" \
    --network "$net" --network-alias psqd-coordinator --network-alias psqd-learner \
    --secret "$(secret server-pem /etc/psqd/tls/server.pem)" \
    --secret "$(secret server-key /etc/psqd/tls/server.key)" \
    --secret "$(secret ca /etc/psqd/tls/ca.pem)" \
    --secret "$(secret token /etc/psqd/token/token)" \
    -v "$work/config/run.toml:/etc/psqd/config/run.toml:ro" \
    -v "$vol:/var/lib/psqd" \
    -e RUST_LOG=info \
    "$image" coordinator up --config /etc/psqd/config/run.toml --run-dir /var/lib/psqd/run \
    --progress lines "${sets[@]}" >/dev/null
podman exec "$coord" sh -c 'ls -l /etc/psqd/tls /etc/psqd/token' || true

logs() {
    local c
    for c in "$@"; do
        printf '\n---- podman logs %s (last lines)\n' "$c" >&2
        podman logs "$c" 2>&1 | tail -n 60 >&2 || true
    done
}
run_logs() {
    logs "$coord" "${actors[@]}"
    if [[ -f $vol/run/logs/learner.log ]]; then
        printf '\n---- %s (last lines)\n' "$vol/run/logs/learner.log" >&2
        tail -n 40 "$vol/run/logs/learner.log" >&2
    fi
}
running() { [[ $(podman inspect -f '{{.State.Running}}' "$1" 2>/dev/null) == true ]]; }
health() { podman exec "$1" coordinator health --ca /etc/psqd/tls/ca.pem --addr "$2" --service "$3"; }

t=$(date +%s)
for i in $(seq 1 60); do
    running "$coord" || {
        run_logs
        fail "the coordinator's container exited before it served"
    }
    if health "$coord" 127.0.0.1:50051 psqd.v1.Coordinator >/dev/null 2>&1 &&
        health "$coord" 127.0.0.1:50052 psqd.v1.Learner >/dev/null 2>&1; then
        echo "coordinator (50051) and learner (50052) SERVING over loopback after $(elapsed "$t")s"
        break
    fi
    ((i < 60)) || {
        run_logs
        fail "the coordinator or the learner did not serve within 60 s"
    }
    sleep 1
done

# From another container on the network, as an actor reaches them: by name, verified with
# the CA. Without the CA (clear text) the servers give no answer.
podman run --rm "${hardening[@]}" --network "$net" \
    --secret "$(secret ca /etc/psqd/tls/ca.pem)" "$image" sh -c '
        set -e
        for s in psqd-coordinator:50051/psqd.v1.Coordinator psqd-learner:50052/psqd.v1.Learner; do
            printf "%s: " "$s"
            coordinator health --addr "${s%%/*}" --ca /etc/psqd/tls/ca.pem --service "${s#*/}"
        done
        if coordinator health --addr psqd-coordinator:50051 --service psqd.v1.Coordinator 2>/dev/null; then
            echo "psqd-coordinator:50051 answered in clear text" >&2
            exit 1
        fi
        echo "psqd-coordinator:50051 in clear text: no answer"'

# ------------------------------------------------------------------------------------------
say "actors: containers ${actors[*]}"
for a in "${actors[@]}"; do
    podman run -d --name "$a" "${hardening[@]}" --network "$net" \
        --secret "$(secret ca /etc/psqd/tls/ca.pem)" \
        --secret "$(secret token /etc/psqd/token/token)" \
        -e RUST_LOG=info \
        "$image" actor run --coordinator psqd-coordinator:50051 \
        --token-file /etc/psqd/token/token --ca /etc/psqd/tls/ca.pem \
        --coordinator-timeout-s 120 >/dev/null
    echo "$a started"
done
podman exec "${actors[0]}" sh -c 'ls -l /etc/psqd/tls /etc/psqd/token' || true

# ------------------------------------------------------------------------------------------
say "the run (at most ${timeout_s}s)"
# The coordinator's lines as they come. It exits when the run is done.
podman logs -f "$coord" 2>&1 | sed -u 's/^/[coordinator] /' &
follow=$!
t=$(date +%s)
code=
while :; do
    if ! running "$coord"; then
        code=$(podman inspect -f '{{.State.ExitCode}}' "$coord")
        break
    fi
    (($(elapsed "$t") <= timeout_s)) || break
    sleep 2
done
sleep 1
kill "$follow" 2>/dev/null || true
wait "$follow" 2>/dev/null || true
[[ -n $code ]] || {
    run_logs
    fail "the run did not finish within ${timeout_s}s"
}
echo "the coordinator's container exited with status $code after $(elapsed "$t")s"
[[ $code == 0 ]] || {
    run_logs
    fail "the coordinator exited with status $code"
}
# Told that the run is over, each actor exits by itself.
for a in "${actors[@]}"; do
    for _ in $(seq 1 60); do
        running "$a" || break
        sleep 1
    done
    ! running "$a" || {
        run_logs
        fail "$a still runs 60 s after the run ended"
    }
    ac=$(podman inspect -f '{{.State.ExitCode}}' "$a")
    echo "$a exited with status $ac: $(podman logs "$a" 2>&1 | tail -n 1)"
    [[ $ac == 0 ]] || {
        run_logs
        fail "$a exited with status $ac"
    }
done

# ------------------------------------------------------------------------------------------
# summary.json's completed flag and its evaluations.
check_summary() {
    local summary=$1
    [[ -f $summary ]] || fail "no $summary"
    if command -v python3 >/dev/null 2>&1; then
        python3 - "$summary" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
print("completed:", json.dumps(s.get("completed")), " wall_seconds:", s.get("wall_seconds"))
for key in ("zero_shot_eval", "final_eval"):
    v = s.get(key)
    if isinstance(v, dict):
        keep = ("level", "episodes", "violation_episodes", "violation_steps", "success_episodes",
                "fallback_steps", "returns")
        print(key + ":", json.dumps({k: v[k] for k in keep if k in v}, sort_keys=True))
EOF
    fi
    grep -Eq '"completed": *true' "$summary" || fail "$summary does not say \"completed\": true"
    echo "$summary: \"completed\": true"
}

say "results"
ls "$vol/run"
check_summary "$vol/run/summary.json"
printf '\n---- %s\n' "$vol/run/report.md"
sed -n '1,/^## Fallbacks/p' "$vol/run/report.md" | sed '$d'
echo "container check: the run completed in containers (run directory $vol/run)"

# ------------------------------------------------------------------------------------------
# podman kube play (4.3) plays Pods, Deployments, PersistentVolumeClaims, ConfigMaps (for
# volumes) and Secrets; it skips StatefulSets and Services. First the manifests as they are,
# then a copy with only the changes podman needs, and a run with it.
kube_play_step() {
    local kdir=$work/kube d k v i t
    mkdir -p "$kdir"
    for x in "${actors[@]}" "$coord"; do podman rm -f "$x" >/dev/null 2>&1 || true; done

    # The Secrets psqd-tls and psqd-token as podman secrets holding a Secret object. Podman
    # 4.3 writes each `data` value into the volume as it stands (no base64 decoding), so the
    # values are the files' text.
    indent() { sed 's/^/    /' "$1"; }
    {
        printf 'apiVersion: v1\nkind: Secret\nmetadata:\n  name: psqd-tls\ndata:\n'
        for k in ca.pem server.pem server.key; do
            printf '  %s: |\n' "$k"
            indent "$certs/$k"
        done
    } >"$kdir/psqd-tls.yaml"
    {
        printf 'apiVersion: v1\nkind: Secret\nmetadata:\n  name: psqd-token\ndata:\n  token: |\n'
        indent "$certs/token"
    } >"$kdir/psqd-token.yaml"
    chmod 0600 "$kdir"/*.yaml
    podman secret create psqd-tls "$kdir/psqd-tls.yaml" >/dev/null
    podman secret create psqd-token "$kdir/psqd-token.yaml" >/dev/null

    say "kube play: deploy/k8s/psqd.yaml as it is (--start=false)"
    set +e
    podman kube play --log-level info --start=false --network "$net" \
        "$repo/deploy/k8s/psqd.yaml" >"$kdir/as-is.log" 2>&1
    k=$?
    set -e
    grep -vE '^[0-9a-f]{64}$|level=info msg="(podman filtering|\[graphdriver\]|Setting parallel|Sysctl)' \
        "$kdir/as-is.log" | head -n 12
    echo "podman kube play exited with status $k"
    kube_pods_rm
    for x in "${kube_volumes[@]}"; do podman volume rm -f "$x" >/dev/null 2>&1 || true; done

    say "kube play: an adapted copy"
    # coordinator.yaml: the ConfigMap, the StatefulSet as a Deployment (no serviceName,
    # podManagementPolicy or volumeClaimTemplates; the claim's volume `run` from a
    # PersistentVolumeClaim run-psqd-0, the name Kubernetes gives it); actors.yaml: the
    # Deployment. Both: the image built here, and `optional: false` on every Secret volume
    # (podman 4.3.1 dereferences the unset field and crashes). Services are left out: network
    # aliases give their names.
    awk -v image="$image" -v out_c="$kdir/coordinator.yaml" -v out_a="$kdir/actors.yaml" '
        function flush(   n, i, l, lines, kind, skip, out, ind) {
            if (doc == "") return
            kind = ""
            if (match(doc, /\nkind: [A-Za-z]+/)) kind = substr(doc, RSTART + 7, RLENGTH - 7)
            n = split(doc, lines, "\n")
            for (i = 2; i < n; i++) {
                l = lines[i]
                if (kind == "StatefulSet") {
                    if (l == "kind: StatefulSet") l = "kind: Deployment"
                    if (l ~ /^  (serviceName|podManagementPolicy): /) continue
                    if (l ~ /^  volumeClaimTemplates:/) skip = 1
                    if (skip) continue
                }
                if (l ~ /^ +image: /) sub(/image: .*/, "image: " image, l)
                out = out l "\n"
                if (kind == "StatefulSet" && l == "      volumes:")
                    out = out "        - name: run\n          persistentVolumeClaim:\n            claimName: run-psqd-0\n"
                if (l ~ /^ +secretName: /) {
                    ind = l
                    sub(/secretName: .*/, "", ind)
                    out = out ind "optional: false\n"
                }
            }
            if (kind == "ConfigMap" || kind == "StatefulSet") printf "---\n%s", out > out_c
            if (kind == "StatefulSet")
                printf "---\napiVersion: v1\nkind: PersistentVolumeClaim\nmetadata:\n  name: run-psqd-0\nspec:\n  accessModes: [ReadWriteOnce]\n  resources:\n    requests:\n      storage: 2Gi\n" > out_c
            if (kind == "Deployment") printf "---\n%s", out > out_a
            doc = ""
        }
        /^---$/ { flush(); doc = "\n"; next }
        doc != "" { doc = doc $0 "\n" }
        END { flush() }' "$repo/deploy/k8s/psqd.yaml"
    if ! grep -q '^kind: Deployment' "$kdir/coordinator.yaml" ||
        ! grep -q '^kind: Deployment' "$kdir/actors.yaml"; then
        fail "could not adapt deploy/k8s/psqd.yaml (no StatefulSet psqd or Deployment psqd-actor found)"
    fi
    echo "the StatefulSet's pod spec, changed (< deploy/k8s/psqd.yaml, > $kdir/coordinator.yaml):"
    diff <(sed -n '/^kind: StatefulSet/,/^---$/p' "$repo/deploy/k8s/psqd.yaml") \
        <(sed -n '/^kind: Deployment/,$p' "$kdir/coordinator.yaml") || true
    echo "the actors' Deployment, changed (> $kdir/actors.yaml):"
    diff <(sed -n '/^kind: Deployment/,$p' "$repo/deploy/k8s/psqd.yaml") \
        <(sed -n '/^kind: Deployment/,$p' "$kdir/actors.yaml") || true

    # The coordinator's pod, with psqd-coordinator and psqd-learner as its names on the network.
    podman kube play --start=false --network "$net:alias=psqd-coordinator,alias=psqd-learner" \
        "$kdir/coordinator.yaml" >/dev/null
    # Podman 4.3 ignores a Secret volume's items and defaultMode: it writes every key, mode
    # 0644, owned by root, into a volume named after the Secret. A token every user can read
    # is refused, so the files get what the kubelet gives them with fsGroup 10001: root:10001,
    # 0440.
    for v in psqd-tls psqd-token; do
        d=$(podman volume inspect -f '{{.Mountpoint}}' "$v")
        (cd "$d" && stat -c "$v (as podman wrote it): %n %A %U:%G" -- *)
        chown root:10001 "$d"/*
        chmod 0440 "$d"/*
    done
    podman pod start psqd-pod-0 >/dev/null
    t=$(date +%s)
    for i in $(seq 1 60); do
        if health psqd-pod-0-coordinator 127.0.0.1:50051 psqd.v1.Coordinator >/dev/null 2>&1; then
            echo "psqd-pod-0-coordinator SERVING after $(elapsed "$t")s"
            break
        fi
        ((i < 60)) || {
            logs psqd-pod-0-coordinator
            fail "the kube-played coordinator did not serve within 60 s"
        }
        sleep 1
    done
    podman kube play --network "$net" "$kdir/actors.yaml" >/dev/null
    podman pod ps --format '{{.Name}} {{.Status}} containers={{.NumberOfContainers}}'
    podman inspect -f '{{.Name}}: user {{.Config.User}}, read-only root {{.HostConfig.ReadonlyRootfs}}, capabilities {{.EffectiveCaps}}, memory limit {{.HostConfig.Memory}}, cpu quota {{.HostConfig.CpuQuota}}/{{.HostConfig.CpuPeriod}}, restart {{.HostConfig.RestartPolicy.Name}}' \
        psqd-pod-0-coordinator psqd-actor-pod-0-actor
    podman inspect -f '{{.Name}}: healthcheck {{.Config.Healthcheck.Test}}' psqd-pod-0-coordinator
    echo "containers sharing the emptyDir volume tmp: $(podman ps --filter volume=tmp --format '{{.Names}}' | tr '\n' ' ')"
    echo "an actor's /etc/psqd/tls (the manifest projects only ca.pem):"
    podman exec psqd-actor-pod-0-actor ls -l /etc/psqd/tls

    # The container script idles once the run is done; the run directory is on the claim's
    # volume.
    say "kube play: the run with the manifests' own budgets (at most ${timeout_s}s)"
    local rd
    rd=$(podman volume inspect -f '{{.Mountpoint}}' run-psqd-0)/run
    t=$(date +%s)
    while ! grep -qs '"phase": "done"' "$rd/run_state.json" || [[ ! -f $rd/summary.json ]]; do
        (($(elapsed "$t") <= timeout_s)) || {
            logs psqd-pod-0-coordinator psqd-actor-pod-0-actor psqd-actor-pod-1-actor
            fail "the kube-played run did not finish within ${timeout_s}s"
        }
        sleep 5
    done
    echo "run_state.json says done after $(elapsed "$t")s"
    # The actors' pods restart their actors (restartPolicy Always): remove them, as the
    # walkthrough scales the Deployment to zero.
    podman pod rm -f -t 5 psqd-actor-pod-0 psqd-actor-pod-1 >/dev/null
    for _ in $(seq 1 30); do
        podman logs psqd-pod-0-coordinator 2>&1 | grep -q 'is complete; idling' && break
        sleep 1
    done
    podman logs psqd-pod-0-coordinator 2>&1 | grep -E '^psqd: ' | sed 's/^/[psqd-pod-0-coordinator] /'
    podman inspect -f '{{.Name}}: restarts {{.RestartCount}}, health {{.State.Health.Status}}' psqd-pod-0-coordinator
    # The results out of the pod, as `kubectl cp` takes them (the volume goes at the end).
    podman cp psqd-pod-0-coordinator:/var/lib/psqd/run "$kdir/run"
    check_summary "$kdir/run/summary.json"
    echo "kube play check: the run completed in kube-played pods (copied to $kdir/run)"
}

if $kube_play; then
    kube_play_step
fi
say "done in $(elapsed "$started")s"
