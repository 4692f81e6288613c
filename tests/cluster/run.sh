#!/usr/bin/env bash
# The farm as a SLURM job across hosts: a cluster of containers, one controller and two compute
# nodes, each with its own hostname and address on a private Docker network (the checks are
# tests/cluster/test_cluster.py, pytest marker `cluster`).
#
#   sudo tests/cluster/run.sh [PYTEST ARGS]   # tests/engine/run.sh runs it on its engine
#
# What it needs it sets up, and undoes what it started, however it ends:
# - a Docker engine and the images' bases (tests/engine/engine.sh: the engine that answers,
#   or a private one stopped by its pid at the end);
# - the node image: the project as the compose farm installs it (docker/trainer.Dockerfile,
#   with the generator's extras: a farm node runs both), plus Debian's slurmctld, slurmd,
#   client and munge (tests/cluster/node.Dockerfile);
# - an internal network (no route out of the machine: the containers reach no registry and
#   nothing else), one munge key shared by the three containers, a generated slurm.conf, and a
#   folder bind-mounted at /shared in all three, the cluster's shared filesystem;
# - at the end: the containers, the network, the images it built and the folder removed.
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=$PWD
PY=${PYTHON:-$ROOT/.venv/bin/python}
say() { echo "cluster: $*"; }

prefix="hinted-cluster-$$"
tag="test-$$"
work=""
engine_cleanup() {
    if [ "${rc:-0}" != 0 ] && [ -n "$work" ]; then
        for role in ctl node1 node2; do
            say "the end of $role's log:"
            docker logs --tail 20 "$prefix-$role" 2>&1 | sed 's/^/  /'
        done
    fi
    say "removing the cluster's containers, network and images"
    for role in ctl node1 node2; do docker rm -f "$prefix-$role" >/dev/null 2>&1; done
    docker network rm "$prefix" >/dev/null 2>&1
    docker image rm "hinted-cluster/node:$tag" "hinted-cluster/project:$tag" >/dev/null 2>&1
    [ -n "$work" ] && rm -rf "$work"
    return 0
}
# shellcheck source=tests/engine/engine.sh
source tests/engine/engine.sh

cluster_started=$(date +%s)
image=${HINTED_CLUSTER_IMAGE:-}  # a node image built before (kept): no build
if [ -z "$image" ]; then
    say "building the node image (bases: $HINTED_TRAINER_BASE; torch: $HINTED_TRAINER_TORCH)"
    docker build -q -f docker/trainer.Dockerfile --build-arg BASE="$HINTED_TRAINER_BASE" \
        --build-arg TORCH="$HINTED_TRAINER_TORCH" --build-arg EXTRAS=trainer,generator \
        -t "hinted-cluster/project:$tag" . >/dev/null
    docker build -q -f tests/cluster/node.Dockerfile \
        --build-arg BASE="hinted-cluster/project:$tag" -t "hinted-cluster/node:$tag" \
        tests/cluster >/dev/null
    image=hinted-cluster/node:$tag
fi

work=$(mktemp -d /tmp/hinted-cluster.XXXXXX)
chmod 755 "$work"
mkdir -p "$work/cluster" "$work/shared"
chmod 1777 "$work/shared"
dd if=/dev/urandom of="$work/cluster/munge.key" bs=1024 count=1 status=none
# the nodes' CPUs are declared (config_overrides), whatever the machine has: the job's steps
# share a 2-core machine. A node silent for SlurmdTimeout is DOWN, its job requeued or failed.
cat >"$work/cluster/slurm.conf" <<EOF
ClusterName=hinted-cluster
SlurmctldHost=ctl
AuthType=auth/munge
CredType=cred/munge
SlurmUser=root
SlurmdUser=root
StateSaveLocation=/var/lib/slurm
SlurmdSpoolDir=/var/spool/slurm
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SlurmdParameters=config_overrides
SchedulerType=sched/backfill
SchedulerParameters=bf_interval=1
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
ReturnToService=2
SlurmdTimeout=30
MinJobAge=600
KillWait=30
NodeName=node[1-2] CPUs=8 Boards=1 SocketsPerBoard=1 CoresPerSocket=8 ThreadsPerCore=1 RealMemory=8000 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
EOF

docker network create --internal "$prefix" >/dev/null
for role in ctl node1 node2; do
    docker run -d --init --name "$prefix-$role" --hostname "$role" \
        --network "$prefix" --network-alias "$role" \
        -v "$work/cluster:/cluster:ro" -v "$work/shared:/shared" \
        "$image" "$([ "$role" = ctl ] && echo ctl || echo node)" >/dev/null
done
idle() { timeout 10 docker exec "$prefix-ctl" sinfo -h -o "%D %T" 2>/dev/null | awk '$2 == "idle" {print $1}'; }
for _ in $(seq 120); do
    [ "$(idle)" = 2 ] && break
    sleep 0.5
done
if [ "$(idle)" != 2 ]; then
    say "the cluster did not come up: $(docker exec "$prefix-ctl" sinfo -N 2>&1)" >&2
    exit 1
fi
docker exec "$prefix-ctl" sinfo -N
say "up in $(($(date +%s) - cluster_started)) s; checks"
export HINTED_CLUSTER_PREFIX=$prefix HINTED_CLUSTER_SHARED=$work/shared
timeout --signal=INT 900 "$PY" -m pytest -m cluster tests/cluster -p no:cacheprovider -v "$@"
