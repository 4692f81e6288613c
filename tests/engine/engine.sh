# Sourced by tests/engine/run.sh and tests/cluster/run.sh (with ROOT, PY and say set, in the
# repository root): a Docker engine with Compose v2 and the images' bases, and a trap that
# undoes what it started when the sourcing script ends, however it ends. A script that sources
# it may define engine_cleanup, which the trap runs first, while the engine still answers.
#
# - the engine: Debian's docker.io where dockerd is missing, and Compose v2 (Debian's newer
#   docker-compose package where this suite's is v1, as bookworm's is);
# - where no engine answers (DOCKER_HOST, or the default socket), a private dockerd with its own
#   data root, exec root, socket and pidfile under a temporary folder, stopped by its pid when
#   the script ends, and its folder removed;
# - where no registry is reachable, the base images from Debian's packages (docker/make-bases.sh)
#   and a CPU-only trainer; torch from the host's local CPU wheel where pip's configuration
#   names one (docker/wheels/, removed again afterwards), otherwise from the index.
# An engine that already answers (DOCKER_HOST exported by a parent script) is used as it is,
# and left running; so are bases named by HINTED_GENERATOR_BASE.
SUITE_V2=${HINTED_COMPOSE_SUITE:-trixie}  # a Debian suite whose docker-compose is Compose v2
declare -F say >/dev/null || say() { echo "engine: $*"; }
started=$(date +%s)

as_root() {
    if [ "$(id -u)" != 0 ]; then
        say "$1 is missing and installing it needs root; run as root or install it" >&2
        exit 2
    fi
}
apt_ready=0
apt_install() {
    as_root "$*"
    if [ "$apt_ready" = 0 ]; then apt-get update -qq; apt_ready=1; fi
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

# --- the engine's programs --------------------------------------------------------------------
if ! command -v dockerd >/dev/null || ! command -v docker >/dev/null; then
    say "installing Debian's docker.io"
    apt_install docker.io
fi
if ! docker compose version >/dev/null 2>&1; then
    candidate=$(apt-cache policy docker-compose 2>/dev/null | awk '/Candidate:/ {print $2}')
    if [ "${candidate%%.*}" = 2 ]; then
        say "installing Debian's docker-compose $candidate"
        apt_install docker-compose
    else
        # this suite's package is Compose v1 (no top-level `name`): take the newer suite's,
        # a static binary, through a private apt state that leaves the host's sources alone
        as_root "Compose v2"
        say "installing docker-compose from Debian $SUITE_V2 (this suite has ${candidate:-none})"
        apt_dir=$(mktemp -d)
        chmod 755 "$apt_dir"  # apt's download user reads and writes there
        echo "deb http://deb.debian.org/debian $SUITE_V2 main" >"$apt_dir/sources.list"
        opts=(-o "Dir::Etc::SourceList=$apt_dir/sources.list" -o Dir::Etc::SourceParts=/dev/null
              -o "Dir::State::Lists=$apt_dir/lists" -o "Dir::Cache=$apt_dir/cache")
        mkdir -p "$apt_dir/lists/partial" "$apt_dir/cache/archives/partial"
        apt-get "${opts[@]}" update -qq
        (cd "$apt_dir" && apt-get "${opts[@]}" download docker-compose 2>/dev/null)
        dpkg -i "$apt_dir"/docker-compose_*.deb >/dev/null
        rm -rf "$apt_dir"
    fi
fi
docker compose version

# --- an engine: the one that answers, or a private one -----------------------------------------
work=""
dockerd_pid=""
staged=()
finish() {
    rc=$?
    set +e
    if declare -F engine_cleanup >/dev/null; then engine_cleanup; fi
    for f in "${staged[@]}"; do rm -f "$f"; done
    if [ -n "$dockerd_pid" ]; then
        say "stopping the private dockerd (pid $dockerd_pid)"
        kill -TERM "$dockerd_pid" 2>/dev/null
        for _ in $(seq 60); do kill -0 "$dockerd_pid" 2>/dev/null || break; sleep 0.5; done
        if kill -0 "$dockerd_pid" 2>/dev/null; then
            say "dockerd did not stop in 30 s; killing it"
            kill -KILL "$dockerd_pid"
        fi
        # whatever it left mounted under its roots, then its folder
        grep -o " $work[^ ]*" /proc/mounts | sort -r | while read -r m; do umount -l "$m"; done
        rm -rf --one-file-system "$work"
    fi
    say "done in $(($(date +%s) - started)) s (exit $rc)"
    exit "$rc"
}
trap finish EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

if docker info >/dev/null 2>&1; then
    say "using the engine at ${DOCKER_HOST:-the default socket}"
else
    as_root "a running Docker engine"
    work=$(mktemp -d /tmp/hinted-engine.XXXXXX)
    # the bridge's MTU: the host's own route out, so that packets leave unfragmented
    dev=$(ip route show default 2>/dev/null | awk '{for (i = 1; i < NF; i++) if ($i == "dev") print $(i + 1); exit}')
    mtu=$(cat "/sys/class/net/${dev:-none}/mtu" 2>/dev/null || echo 1500)
    say "starting a private dockerd in $work (mtu $mtu)"
    dockerd --data-root "$work/data" --exec-root "$work/exec" --pidfile "$work/docker.pid" \
        --host "unix://$work/docker.sock" --mtu "$mtu" >"$work/dockerd.log" 2>&1 &
    dockerd_pid=$!
    export DOCKER_HOST="unix://$work/docker.sock"
    for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 0.5; done
    if ! docker info >/dev/null 2>&1; then
        say "the private dockerd did not start; its log:" >&2
        tail -20 "$work/dockerd.log" >&2
        exit 1
    fi
fi

# --- base images -------------------------------------------------------------------------------
if [ -z "${HINTED_GENERATOR_BASE:-}" ]; then
    if docker image inspect python:3.11-slim >/dev/null 2>&1 \
        || timeout 60 docker pull -q python:3.11-slim >/dev/null 2>&1; then
        export HINTED_GENERATOR_BASE=python:3.11-slim
    else
        say "no registry reachable: the base from Debian's packages (docker/make-bases.sh)"
        if ! docker image inspect hinted-networks/base:bookworm >/dev/null 2>&1; then
            command -v debootstrap >/dev/null || apt_install debootstrap
            docker/make-bases.sh hinted-networks/base:bookworm
        fi
        export HINTED_GENERATOR_BASE=hinted-networks/base:bookworm
    fi
fi
# the CUDA image is GBs and runs nothing here: the CPU-only trainer on the generator's base
export HINTED_TRAINER_BASE=${HINTED_TRAINER_BASE:-$HINTED_GENERATOR_BASE}
export HINTED_TRAINER_TORCH=${HINTED_TRAINER_TORCH:-cpu}

# --- torch from the host's local wheels, where pip's configuration has a CPU-only one ----------
if [ "$HINTED_TRAINER_TORCH" = cpu ] && ! ls docker/wheels/torch-*.whl >/dev/null 2>&1; then
    links=$( { "$PY" -m pip config list 2>/dev/null | sed -n "s/^[^=]*find-links='\(.*\)'$/\1/p"
               echo "${PIP_FIND_LINKS:-}"; } | tr ' ' '\n' | sed 's|^file://||' | sort -u)
    for d in $links; do
        wheel=$(ls "$d"/torch-*+cpu-cp311-*linux*_x86_64.whl 2>/dev/null | sort -V | tail -1 || true)
        if [ -n "$wheel" ]; then
            say "torch from the local wheel $wheel"
            ln -f "$wheel" docker/wheels/ 2>/dev/null || cp "$wheel" docker/wheels/
            staged+=("docker/wheels/$(basename "$wheel")")
            break
        fi
    done
fi

