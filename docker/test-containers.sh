#!/usr/bin/env bash
# make test-containers: build the image offline, run docker-compose.yml plain and secured, and check that each
# run's trajectory.csv equals `tubempc sim`'s bit for bit (docs/containers.md). Tears down what it started:
# the containers, and the Docker engine when this script started it. Needs root (the engine) or a running engine.
#   PY        the project's Python (default .venv/bin/python)
#   KEEP=1    keep the temporary folder (the runs' outputs and logs)
#   TUBEMPC_BASE  the base image's tag (default tubempc-base:bookworm)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
TUBEMPC=$(dirname "$PY")/tubempc
BASE=${TUBEMPC_BASE:-tubempc-base:bookworm}  # made by debootstrap when missing
TMP=$(mktemp -d /tmp/tubempc-containers.XXXXXX)
STARTED_DOCKERD=
PROJECTS=()
T0=$(date +%s)
say() { echo "test-containers [$(( $(date +%s) - T0 )) s]: $*"; }

compose_cmd() {
    if docker compose version >/dev/null 2>&1; then echo "docker compose"; else echo "docker-compose"; fi
}

cleanup() {
    local rc=$?
    for p in "${PROJECTS[@]}"; do
        $COMPOSE -p "$p" -f docker-compose.yml -f docker/compose.test.yml down --remove-orphans -t 5 >/dev/null 2>&1 || true
    done
    if [ -n "$STARTED_DOCKERD" ]; then
        kill "$STARTED_DOCKERD" 2>/dev/null || true
        for _ in $(seq 50); do kill -0 "$STARTED_DOCKERD" 2>/dev/null || break; sleep 0.2; done
        say "stopped the Docker engine it started (pid $STARTED_DOCKERD)"
    fi
    if [ -n "${NET_BEFORE:-}" ] && [ "$(net_state)" != "$NET_BEFORE" ]; then
        echo "test-containers: the machine's firewall or forwarding changed during the run" >&2
        rc=1
    fi
    if [ -n "${KEEP:-}" ]; then say "kept $TMP"; else rm -rf "$TMP"; fi
    exit $rc
}
trap cleanup EXIT

net_state() { { iptables-save 2>/dev/null | grep -v '^#'; sysctl -n net.ipv4.ip_forward 2>/dev/null; } || true; }

# --- tools: Debian's packages, installed when missing (as root)
need=()
command -v dockerd >/dev/null || need+=(docker.io)
command -v debootstrap >/dev/null || need+=(debootstrap)
docker compose version >/dev/null 2>&1 || command -v docker-compose >/dev/null || need+=(docker-compose)
if [ ${#need[@]} -gt 0 ]; then
    say "installing ${need[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
COMPOSE=$(compose_cmd)

# --- the engine: started here without touching the firewall, forwarding or bridges, unless one runs already
NET_BEFORE=$(net_state)
if ! docker info >/dev/null 2>&1; then
    dockerd --iptables=false --ip-forward=false --ip-masq=false --bridge=none --host-gateway-ip=127.0.0.1 \
        >"$TMP/dockerd.log" 2>&1 &
    STARTED_DOCKERD=$!
    for _ in $(seq 100); do docker info >/dev/null 2>&1 && break; sleep 0.2; done
    docker info >/dev/null 2>&1 || { cat "$TMP/dockerd.log" >&2; echo "test-containers: dockerd did not start" >&2; exit 1; }
    say "started a Docker engine (pid $STARTED_DOCKERD, --iptables=false --bridge=none)"
fi

# --- the base image: Debian bookworm made by debootstrap (no registry can be reached), kept between runs
if ! docker image inspect "$BASE" >/dev/null 2>&1; then
    say "making $BASE with debootstrap"
    debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates bookworm "$TMP/rootfs" \
        >"$TMP/debootstrap.log" 2>&1 || { tail "$TMP/debootstrap.log" >&2; exit 1; }
    tar -C "$TMP/rootfs" -c . | docker import - "$BASE" >/dev/null
    rm -rf "$TMP/rootfs"
fi

# --- the wheelhouse: the versions installed in the project's venv, so the image computes what `sim` does here
say "filling wheelhouse/"
"$PY" -m pip freeze --exclude-editable 2>/dev/null | grep -v '^-e ' >"$TMP/constraints.txt"
if ! "$PY" -m pip install -q --dry-run --ignore-installed --no-index --find-links wheelhouse \
        -c "$TMP/constraints.txt" . "setuptools>=68" >/dev/null 2>&1; then  # else it holds them already
    "$PY" -m pip wheel -q -w wheelhouse -c "$TMP/constraints.txt" . "setuptools>=68" 2>&1 | { grep -v '^WARNING: Location' || true; }
    rm -f wheelhouse/tubempc-*.whl  # the project is built from its sources in the image
fi

say "building the image (offline: --network none)"
docker build -q --network none --build-arg BASE="$BASE" -t tubempc . >/dev/null

say "tubempc sim (the reference)"
# computed as the image computes: the containers inherit none of this machine's OPENBLAS_* settings, and these change
# LAPACK's last bits (OPENBLAS_CORETYPE=Haswell here, where OpenBLAS would pick AVX-512 kernels: the terminal P and K
# of the design differed in their last digits, and the trajectory from its first plan on), so none here either, and
# a cache of its own (a design cached under other settings has other last bits)
unset_blas=()
for v in $(compgen -e | grep '^OPENBLAS_' || true); do unset_blas+=(-u "$v"); done
env "${unset_blas[@]}" TUBEMPC_CACHE="$TMP/reference-cache" "$TUBEMPC" sim scenarios/paper.toml --out "$TMP/sim" \
    --rerun off >/dev/null

deploy() {  # deploy NAME compose-files...: up, wait for the plant, compare, down
    local name=$1; shift
    local project="tubempc-test-$$-$name" files=()
    for f in "$@"; do files+=(-f "$f"); done
    PROJECTS+=("$project")
    mkdir -p "$TMP/$name"
    chmod 777 "$TMP/$name"  # the containers run as uid 1000
    export TUBEMPC_OUT="$TMP/$name"
    TUBEMPC_PORT=$("$PY" -c "from tubempc.protocol.net import free_ports; print(free_ports(1)[0])")
    export TUBEMPC_PORT
    say "$name: $COMPOSE up (port $TUBEMPC_PORT)"
    $COMPOSE -p "$project" "${files[@]}" up -d --no-build >"$TMP/$name.up.log" 2>&1 || {
        cat "$TMP/$name.up.log" >&2; exit 1; }
    local plant code
    plant=$($COMPOSE -p "$project" "${files[@]}" ps -q plant)
    code=$(timeout 600 docker wait "$plant" || echo timeout)
    $COMPOSE -p "$project" "${files[@]}" logs --no-color >"$TMP/$name.log" 2>&1 || true
    $COMPOSE -p "$project" "${files[@]}" down --remove-orphans -t 5 >/dev/null 2>&1
    if [ "$code" != 0 ]; then
        tail -n 30 "$TMP/$name.log" >&2
        echo "test-containers: $name: the plant exited with $code" >&2
        exit 1
    fi
    if ! cmp -s "$TMP/sim/trajectory.csv" "$TMP/$name/trajectory.csv"; then
        echo "test-containers: $name: trajectory.csv differs from tubempc sim's" >&2
        exit 1
    fi
    say "$name: trajectory.csv equals tubempc sim's bit for bit ($(wc -l <"$TMP/$name/trajectory.csv") lines)"
}

deploy plain docker-compose.yml docker/compose.test.yml

"$TUBEMPC" secure scenarios/paper.toml --out "$TMP/secure" --host router --run compose >/dev/null
chown -R 1000 "$TMP/secure"  # each container reads its own key as uid 1000
export TUBEMPC_SECURE="$TMP/secure"
deploy secure docker-compose.yml docker-compose.secure.yml docker/compose.test.yml docker/compose.test-secure.yml

echo "test-containers: 2 passed, 0 failed"
