#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, for the tests of `rdattack experiments run --on
# slurm` and for trying it out: munge with a fresh key, slurmctld and slurmd with localhost
# as controller and compute node, no cgroups, no accounting database.
#   scripts/slurm-local.sh start    # prints the line to export (SLURM_CONF=...)
#   scripts/slurm-local.sh stop
#   scripts/slurm-local.sh status
# State lives in $SLURM_LOCAL_DIR (default /tmp/rdattack-slurm). Needs slurm-wlm and munge
# (`make setup SLURM=1`) and root (the daemons run as root here).
set -euo pipefail
DIR=${SLURM_LOCAL_DIR:-/tmp/rdattack-slurm}
CONF=$DIR/slurm.conf
PORT=${SLURM_LOCAL_PORT:-6917}
say() { printf '[slurm-local] %s\n' "$*" >&2; }

pidof_file() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null && cat "$1"; }

stop() {
  # The jobs first (their runs save and stop), then the daemons.
  if SLURM_CONF=$CONF scontrol ping 2>/dev/null | grep -q "is UP"; then
    SLURM_CONF=$CONF scancel --me 2>/dev/null || true
    for _ in $(seq 100); do
      [ -z "$(SLURM_CONF=$CONF squeue -h --me 2>/dev/null)" ] && break
      sleep 0.2
    done
  fi
  for f in slurmd slurmctld munged; do
    if p=$(pidof_file "$DIR/$f.pid"); then kill "$p" 2>/dev/null || true; fi
  done
  for _ in $(seq 50); do
    alive=0
    for f in slurmd slurmctld munged; do pidof_file "$DIR/$f.pid" >/dev/null && alive=1; done
    [ $alive = 0 ] && break
    sleep 0.1
  done
  say "stopped (state kept in $DIR)"
}

start() {
  for b in munged slurmctld slurmd sbatch; do
    command -v "$b" >/dev/null || { echo "[slurm-local] $b is missing: make setup SLURM=1 installs slurm-wlm and munge" >&2; exit 2; }
  done
  if SLURM_CONF=$CONF scontrol ping 2>/dev/null | grep -q "is UP"; then
    say "already running"
    echo "export SLURM_CONF=$CONF"
    return
  fi
  stop >/dev/null 2>&1 || true
  mkdir -p "$DIR"/{state,spool,log,munge}
  chmod 700 "$DIR/munge"
  [ -f "$DIR/munge/munge.key" ] || { head -c 1024 /dev/urandom > "$DIR/munge/munge.key"; chmod 400 "$DIR/munge/munge.key"; }
  host=$(hostname -s)
  cpus=$(nproc)
  mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024 ))
  cat > "$CONF" <<CONF
ClusterName=rdattack-local
SlurmctldHost=$host(127.0.0.1)
AuthType=auth/munge
AuthInfo=socket=$DIR/munge/socket
CredType=cred/munge
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
ReturnToService=2
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldPort=$PORT
SlurmdPort=$((PORT + 1))
SlurmdSpoolDir=$DIR/spool
StateSaveLocation=$DIR/state
SlurmUser=root
SlurmdUser=root
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
# Time for a run's learner to save its checkpoint between SIGTERM and SIGKILL.
KillWait=30
MinJobAge=600
InactiveLimit=0
NodeName=$host NodeAddr=127.0.0.1 NodeHostname=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
CONF
  munged --key-file="$DIR/munge/munge.key" --socket="$DIR/munge/socket" --pid-file="$DIR/munged.pid" \
    --log-file="$DIR/log/munged.log" --seed-file="$DIR/munge/seed" --force
  SLURM_CONF=$CONF slurmctld -c -f "$CONF"
  SLURM_CONF=$CONF slurmd -f "$CONF"
  for _ in $(seq 100); do
    if SLURM_CONF=$CONF sinfo -h -o %t 2>/dev/null | grep -q idle; then
      say "up: one node ($host, $cpus CPUs), partition debug; state in $DIR"
      echo "export SLURM_CONF=$CONF"
      return
    fi
    sleep 0.2
  done
  echo "[slurm-local] the cluster did not come up; logs in $DIR/log" >&2
  exit 1
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) SLURM_CONF=$CONF sinfo && SLURM_CONF=$CONF squeue ;;
  *) echo "usage: $0 start|stop|status" >&2; exit 2 ;;
esac
