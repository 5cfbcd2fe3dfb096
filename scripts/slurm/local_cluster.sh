#!/usr/bin/env bash
# A single-node Slurm on this machine, for the test of the sharded cache build (and for trying the
# array scripts before a real cluster): munge, slurmctld and slurmd on localhost, no cgroup plugins,
# state under $UNIHAND_SLURM_DIR (default /tmp/unihand-slurm).
#   start: install Debian's slurm-wlm pieces and munge if missing (needs root), write slurm.conf,
#          start the daemons and wait until the node is idle; prints `export SLURM_CONF=...`.
#   stop:  stop the daemons this script started.
set -euo pipefail
dir="${UNIHAND_SLURM_DIR:-/tmp/unihand-slurm}"
conf="$dir/slurm.conf"

start() {
  if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v sbatch >/dev/null || ! command -v munged >/dev/null; then
    [[ "$(id -u)" -eq 0 ]] || { echo "local_cluster: slurm and munge are not installed and this is not root" >&2; exit 1; }
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >&2
    apt-get install -y -qq slurmctld slurmd slurm-client munge >&2
  fi
  mkdir -p "$dir/state" "$dir/spool" "$dir/log"
  # munge: its key comes with the package; the daemon runs as the munge user
  mkdir -p /run/munge /var/log/munge /var/lib/munge
  chown munge:munge /run/munge /var/log/munge /var/lib/munge 2>/dev/null || true
  if [[ ! -s /etc/munge/munge.key ]]; then
    mungekey --create --keyfile /etc/munge/munge.key >&2 2>/dev/null || dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 2>/dev/null
    chown munge:munge /etc/munge/munge.key; chmod 400 /etc/munge/munge.key
  fi
  if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
    runuser -u munge -- /usr/sbin/munged >&2
  fi
  local host cpus mem
  host="$(hostname -s)"
  cpus="$(nproc)"
  mem="$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 2048 ))"
  cat > "$conf" <<CONF
ClusterName=unihand-ci
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU_Memory
MpiDefault=none
ReturnToService=2
SchedulerType=sched/backfill
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=ci Nodes=ALL Default=YES MaxTime=INFINITE State=UP
CONF
  echo "# no cgroup plugins: task/none, proctrack/linuxproc" > "$dir/cgroup.conf"
  export SLURM_CONF="$conf"
  stop_daemons quiet
  slurmctld -c -f "$conf" >&2
  slurmd -f "$conf" >&2
  for _ in $(seq 60); do
    if sinfo -h -o '%T' 2>/dev/null | grep -qE '^(idle|mixed)'; then
      echo "export SLURM_CONF=$conf"
      return 0
    fi
    sleep 1
  done
  echo "local_cluster: the node did not become idle in 60 s; logs in $dir/log" >&2
  sinfo >&2 || true
  tail -n 20 "$dir/log/"*.log >&2 || true
  exit 1
}

stop_daemons() {
  for d in slurmd slurmctld; do
    if [[ -f "$dir/$d.pid" ]]; then
      kill "$(cat "$dir/$d.pid")" 2>/dev/null || true
      rm -f "$dir/$d.pid"
    fi
  done
  [[ "${1:-}" == quiet ]] || echo "local_cluster: stopped" >&2
}

case "${1:-}" in
  start) start ;;
  stop) stop_daemons ;;
  *) echo "usage: $0 start|stop" >&2; exit 2 ;;
esac
