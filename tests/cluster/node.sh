#!/bin/bash
# A test cluster node's PID 1 (behind docker's --init): munged with the cluster's key, then
# slurmctld (role ctl) or slurmd (role node) in the foreground, from the shared slurm.conf.
set -euo pipefail
role=${1:?give the role: ctl or node}
install -d -o munge -g munge -m 700 /etc/munge /var/lib/munge /var/log/munge
install -d -o munge -g munge -m 755 /run/munge
install -o munge -g munge -m 400 /cluster/munge.key /etc/munge/munge.key
runuser -u munge -- munged
for _ in $(seq 40); do [ -S /run/munge/munge.socket.2 ] && break; sleep 0.25; done
mkdir -p /var/spool/slurm /var/lib/slurm /var/log/slurm
export SLURM_CONF=/cluster/slurm.conf
case "$role" in
    ctl) exec slurmctld -D -i -f "$SLURM_CONF" ;;
    node) exec slurmd -D -f "$SLURM_CONF" ;;
    *) echo "node.sh: role $role: ctl or node" >&2; exit 2 ;;
esac
