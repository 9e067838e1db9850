#!/usr/bin/env bash
# A single-node Slurm cluster on this host, to try and test `experiments/sweep.py --launcher slurm`:
#
#   sudo experiments/slurm/local_cluster.sh up      # install if missing, configure, start, wait for the node
#   export SLURM_CONF=/tmp/reparam-slurm/slurm.conf  # what `up` prints: sinfo, sbatch, squeue then use it
#   sudo experiments/slurm/local_cluster.sh down    # stop the daemons this script started
#
# munged, slurmctld and slurmd run here as root (SlurmUser=root), with every CPU of the host on one node,
# proctrack/linuxproc (no cgroups needed) and select/cons_tres. Everything the cluster writes (config, state,
# logs, pid files) lives in $REPARAM_SLURM_DIR (default /tmp/reparam-slurm); /etc/slurm is not touched, so a
# real cluster's configuration on the host is left alone. `down` stops only the processes whose pid files
# `up` wrote. The directory must be root's alone: `up` creates it with mode 700, and both commands refuse one
# that is a symlink, not root's or open to others (whoever controls slurm.conf or the pid files controls what
# root runs or kills).
set -euo pipefail

dir="${REPARAM_SLURM_DIR:-/tmp/reparam-slurm}"
conf="$dir/slurm.conf"
export SLURM_CONF="$conf"

die() {
  echo "local_cluster.sh: $*" >&2
  exit 1
}

own_dir() {
  # $dir is root's alone, or it does not exist yet and is created so (mkdir fails if another user made it first)
  if [ -L "$dir" ]; then
    die "$dir is a symlink: refusing it (remove it, or set REPARAM_SLURM_DIR to a directory of root's)"
  fi
  if [ ! -e "$dir" ]; then
    [ "${1:-}" = create ] || return 0
    mkdir -m 700 "$dir" || die "cannot create $dir"
  fi
  local owner mode
  owner="$(stat -c %u "$dir")"
  mode="$(stat -c %a "$dir")"
  if [ ! -d "$dir" ] || [ "$owner" != 0 ] || [ "$mode" != 700 ]; then
    die "$dir is not a directory of root's with mode 700 (owner uid $owner, mode $mode): another user could control slurm.conf and the pid files; remove it, or set REPARAM_SLURM_DIR"
  fi
}

install_if_missing() {
  command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null && return
  [ "$(id -u)" -eq 0 ] || die "Slurm is not installed and installing it needs root (apt-get install slurm-wlm munge)"
  echo "installing slurm-wlm and munge from Debian's packages ..."
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null
}

write_config() {
  local host cpus mem_mb
  host="$(hostname -s)"
  cpus="$(nproc)"
  mem_mb=$(($(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024)) # leave 1 GB to the host
  mkdir -p "$dir/state" "$dir/spool" "$dir/log"
  cat >"$conf" <<EOF
# written by experiments/slurm/local_cluster.sh
ClusterName=reparam-local
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=cred_expire=10  # a requeued job waits this long before it may start again (default 120 s)
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU_Memory
SchedulerType=sched/backfill
MpiDefault=none
ReturnToService=2
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
JobAcctGatherType=jobacct_gather/none
KillWait=30
MinJobAge=60
NodeName=$host CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
}

start_munge() {
  if munge -n >/dev/null 2>&1 </dev/null; then
    return # a munged is already running (the host's own): use it
  fi
  mkdir -p /run/munge
  chown munge:munge /run/munge 2>/dev/null || true
  [ -f /etc/munge/munge.key ] || die "no /etc/munge/munge.key (reinstall munge, or run mungekey)"
  # Debian's munged runs as the munge user when started by root through its init script; started directly it
  # must be told that root is fine.
  munged --force --pid-file="$dir/munged.pid" 2>"$dir/log/munged.err" || runuser -u munge -- munged --pid-file="$dir/munged.pid"
  for _ in $(seq 50); do
    munge -n >/dev/null 2>&1 </dev/null && return
    sleep 0.1
  done
  die "munged did not start (see $dir/log/munged.err)"
}

up() {
  [ "$(id -u)" -eq 0 ] || die "run as root: the daemons run as SlurmUser=root"
  own_dir create
  install_if_missing
  if [ -f "$dir/slurmctld.pid" ] && kill -0 "$(cat "$dir/slurmctld.pid")" 2>/dev/null; then
    echo "already up ($conf)"
  else
    write_config
    start_munge
    slurmctld -c -f "$conf" # -c: a clean start, no state from an earlier cluster
    slurmd -f "$conf"
  fi
  for _ in $(seq 100); do
    state="$(sinfo -h -o %T 2>/dev/null || true)"
    if [ "$state" = "idle" ] || [ "$state" = "mixed" ] || [ "$state" = "allocated" ]; then
      echo "Slurm is up: node $(hostname -s), $(nproc) CPUs, partition debug; now run"
      echo "  export SLURM_CONF=$conf"
      return
    fi
    sleep 0.2
  done
  die "the node did not become idle in 20 s (sinfo says '${state:-nothing}'; logs in $dir/log)"
}

stop_pid_file() {
  local file="$1" pid
  [ -f "$file" ] || return 0
  pid="$(cat "$file")"
  if kill "$pid" 2>/dev/null; then
    for _ in $(seq 100); do
      kill -0 "$pid" 2>/dev/null || break
      sleep 0.1
    done
  fi
  rm -f "$file"
}

down() {
  own_dir
  [ -f "$conf" ] && scancel --full --quiet --user="$(id -un)" 2>/dev/null || true
  stop_pid_file "$dir/slurmd.pid"
  stop_pid_file "$dir/slurmctld.pid"
  stop_pid_file "$dir/munged.pid"
  echo "Slurm is down"
}

case "${1:-}" in
  up) up ;;
  down) down ;;
  *) die "usage: $0 up|down" ;;
esac
