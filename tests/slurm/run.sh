#!/usr/bin/env bash
# The farm on a real SLURM: a single-node cluster started here, the job hinted-farm slurm writes
# submitted with the real sbatch (the checks are tests/slurm/test_slurm.py, pytest marker `slurm`).
#
#   sudo tests/slurm/run.sh [PYTEST ARGS]   # .ci/run runs it after the unit tests
#
# What it needs it sets up, and undoes what it started:
# - Debian's slurmctld, slurmd, slurm-client and munge where they are missing;
# - munged with its own key and socket, slurmctld and slurmd with a generated slurm.conf, all
#   under a temporary folder (state, spool, logs, pid files), on free ports: the machine's own
#   SLURM configuration (/etc/slurm) and services are never touched;
# - when this script ends, however it ends: every job cancelled, each daemon stopped by its
#   pid, the folder removed.
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=$PWD
PY=${PYTHON:-$ROOT/.venv/bin/python}
say() { echo "slurm: $*"; }
started=$(date +%s)

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null \
    || ! command -v sbatch >/dev/null || ! command -v munged >/dev/null; then
    if [ "$(id -u)" != 0 ]; then
        say "SLURM is missing and installing it needs root; run as root or install slurm-wlm" >&2
        exit 2
    fi
    say "installing Debian's slurmctld, slurmd, slurm-client and munge"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        slurmctld slurmd slurm-client munge >/dev/null
fi
if [ "$(id -u)" != 0 ]; then
    say "slurmd runs jobs as their user and needs root here; run as root" >&2
    exit 2
fi

work=$(mktemp -d /tmp/hinted-slurm.XXXXXX)
chmod 755 "$work"
pids=()
finish() {
    rc=$?
    set +e
    if [ -n "${SLURM_CONF:-}" ] && [ -f "$SLURM_CONF" ]; then
        scancel --full --quiet --user "$(id -un)" 2>/dev/null
        for _ in $(seq 30); do [ -z "$(squeue -h 2>/dev/null)" ] && break; sleep 1; done
    fi
    for name in slurmd slurmctld munged; do
        pid=$(cat "$work/$name.pid" 2>/dev/null)
        [ -n "$pid" ] || continue
        kill -TERM "$pid" 2>/dev/null
        for _ in $(seq 40); do kill -0 "$pid" 2>/dev/null || break; sleep 0.25; done
        kill -0 "$pid" 2>/dev/null && { say "$name did not stop in 10 s; killing it"; kill -KILL "$pid"; }
    done
    if [ "$rc" != 0 ]; then
        for log in "$work"/slurmctld.log "$work"/slurmd.log; do
            [ -f "$log" ] && { say "the end of $log:"; tail -n 15 "$log"; }
        done
    fi
    rm -rf "$work"
    say "done in $(($(date +%s) - started)) s (exit $rc)"
    exit "$rc"
}
trap finish EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# munge: its own key (root-owned, 0600) and socket
mkdir -m 700 "$work/munge"
dd if=/dev/urandom of="$work/munge/munge.key" bs=1024 count=1 status=none
chmod 600 "$work/munge/munge.key"
munged --force --key-file="$work/munge/munge.key" --socket="$work/munge/munge.sock" \
    --pid-file="$work/munged.pid" --log-file="$work/munge/munged.log" \
    --seed-file="$work/munge/munged.seed"
for _ in $(seq 20); do [ -S "$work/munge/munge.sock" ] && break; sleep 0.25; done

# slurm.conf: this host as the controller and the one node, free ports, private folders. The node
# declares 48 CPUs and 4 GPUs whatever the machine has (SlurmdParameters=config_overrides; the
# GPUs are character devices with /dev/null's numbers): the test job's steps run side by side
# on a 2-core machine, and the committed 2-node, 4-GPU example passes `sbatch --test-only`
# against this node and a second one declared DOWN (nothing ever runs there). Memory is not a
# consumable (CR_Core), so steps share it. The backfill scheduler every second, so that jobs
# start at once.
read -r ctld_port slurmd_port < <("$PY" -c '
import socket
socks = [socket.socket() for _ in range(2)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*(s.getsockname()[1] for s in socks))')
host=$(hostname -s)
mkdir -p "$work/state" "$work/spool" "$work/gpu"
for i in 0 1 2 3; do mknod "$work/gpu/$i" c 1 3; done
cat >"$work/gres.conf" <<EOF
NodeName=$host Name=gpu File=$work/gpu/[0-3]
NodeName=$host-b Name=gpu Count=4
EOF
cat >"$work/slurm.conf" <<EOF
ClusterName=hinted-test
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=$ctld_port
SlurmdPort=$slurmd_port
AuthType=auth/munge
AuthInfo=socket=$work/munge/munge.sock
CredType=cred/munge
SlurmUser=root
SlurmdUser=root
StateSaveLocation=$work/state
SlurmdSpoolDir=$work/spool
SlurmctldPidFile=$work/slurmctld.pid
SlurmdPidFile=$work/slurmd.pid
SlurmctldLogFile=$work/slurmctld.log
SlurmdLogFile=$work/slurmd.log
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
MinJobAge=600
KillWait=30
GresTypes=gpu
NodeName=$host NodeAddr=127.0.0.1 CPUs=48 Boards=1 SocketsPerBoard=1 CoresPerSocket=48 ThreadsPerCore=1 RealMemory=200000 Gres=gpu:4 State=UNKNOWN
NodeName=$host-b NodeAddr=127.0.0.2 CPUs=48 Boards=1 SocketsPerBoard=1 CoresPerSocket=48 ThreadsPerCore=1 RealMemory=200000 Gres=gpu:4 State=DOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
EOF
export SLURM_CONF=$work/slurm.conf
say "starting slurmctld and slurmd in $work (ports $ctld_port, $slurmd_port)"
slurmctld -i -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF"
state() { sinfo -h -n "$host" -o %T 2>/dev/null; }
for _ in $(seq 60); do
    [ "$(state)" = idle ] && break
    sleep 0.5
done
if [ "$(state)" != idle ]; then
    say "the node did not come up: $(sinfo -h -N -o '%N %T %E' 2>&1)" >&2
    exit 1
fi
sinfo

say "checks"
timeout --signal=INT 900 "$PY" -m pytest -m slurm tests/slurm -p no:cacheprovider -v "$@"
