#!/usr/bin/env bash
# A single-node Slurm cluster for rhpipe's tests, from Debian's packages, as root, without
# systemd or cgroups.
#   scripts/slurm.sh start   install if needed, configure, start munged + slurmctld + slurmd,
#                            wait until the node takes jobs; prints `export SLURM_CONF=...`
#   scripts/slurm.sh stop    stop the daemons this script started (from their pid files)
#   scripts/slurm.sh install only install the packages (test.sh: while the tests compile)
# Every daemon it starts writes a pid file under $RHPIPE_SLURM_DIR; `stop` only touches those.
set -euo pipefail

DIR=${RHPIPE_SLURM_DIR:-/tmp/rhpipe-test-slurm}
CONF=$DIR/etc/slurm.conf
HOST=$(hostname -s)
export SLURM_CONF=$CONF

pid_alive() { # pid_alive PIDFILE NAME: the pid file names a live (non-zombie) process called NAME
  local pid
  pid=$(cat "$1" 2>/dev/null) || return 1
  [ -n "$pid" ] && [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$2" ] &&
    ! grep -q '^State:[[:space:]]*Z' "/proc/$pid/status" 2>/dev/null
}

stop_daemon() { # stop_daemon PIDFILE NAME
  if pid_alive "$1" "$2"; then
    local pid; pid=$(cat "$1")
    kill -TERM "$pid"
    for _ in $(seq 50); do pid_alive "$1" "$2" || break; sleep 0.1; done
    pid_alive "$1" "$2" && kill -KILL "$pid"
    echo "stopped $2 ($pid)"
  fi
  rm -f "$1"
}

if [ "${1:-start}" = stop ]; then
  stop_daemon "$DIR/run/slurmd.pid" slurmd
  stop_daemon "$DIR/run/slurmctld.pid" slurmctld
  stop_daemon "$DIR/run/munged.pid" munged
  exit 0
fi

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v sbatch >/dev/null || ! command -v munged >/dev/null; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get -o DPkg::Lock::Timeout=300 update -qq
  apt-get -o DPkg::Lock::Timeout=300 install -y -qq --no-install-recommends slurm-wlm slurmctld slurmd slurm-client munge >/dev/null
fi
[ "${1:-start}" = install ] && exit 0

# munge: the key, its folders, and a daemon with a pid file of ours.
mkdir -p "$DIR/etc" "$DIR/run" "$DIR/log" "$DIR/state/ctld" "$DIR/state/d" "$DIR/munge"
[ -s /etc/munge/munge.key ] || mungekey --create --keyfile=/etc/munge/munge.key
chown munge:munge /etc/munge/munge.key && chmod 0400 /etc/munge/munge.key
install -d -o munge -g munge -m 0755 /run/munge
install -d -o munge -g munge -m 0700 /var/log/munge
install -d -o munge -g munge -m 0711 /var/lib/munge
chown munge:munge "$DIR/munge"
if ! pid_alive "$DIR/run/munged.pid" munged; then
  runuser -u munge -- /usr/sbin/munged --pid-file="$DIR/munge/munged.pid"
  for _ in $(seq 50); do [ -s "$DIR/munge/munged.pid" ] && break; sleep 0.1; done
  cp "$DIR/munge/munged.pid" "$DIR/run/munged.pid"
fi
for _ in $(seq 50); do munge -n | unmunge >/dev/null 2>&1 && break; sleep 0.1; done
munge -n | unmunge >/dev/null

# slurm.conf: one node with the hardware slurmd detects, one partition, no accounting.
HARDWARE=$(slurmd -C | head -n1 | sed -E 's/^NodeName=[^ ]+ //')
cat > "$CONF.new" <<CONF
ClusterName=rhpipe-test
SlurmctldHost=$HOST(127.0.0.1)
SlurmUser=root
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation=$DIR/state/ctld
SlurmdSpoolDir=$DIR/state/d
SlurmctldPidFile=$DIR/run/slurmctld.pid
SlurmdPidFile=$DIR/run/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SwitchType=switch/none
SchedulerType=sched/backfill
SchedulerParameters=batch_sched_delay=0
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MailProg=/bin/true
NodeName=$HOST NodeAddr=127.0.0.1 $HARDWARE State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
CONF
started_ctld=0
if ! cmp -s "$CONF.new" "$CONF"; then
  mv "$CONF.new" "$CONF"
  stop_daemon "$DIR/run/slurmd.pid" slurmd
  stop_daemon "$DIR/run/slurmctld.pid" slurmctld
else
  rm -f "$CONF.new"
fi
if ! pid_alive "$DIR/run/slurmctld.pid" slurmctld; then /usr/sbin/slurmctld -f "$CONF"; started_ctld=1; fi
if ! pid_alive "$DIR/run/slurmd.pid" slurmd; then /usr/sbin/slurmd -f "$CONF"; fi

state=
for _ in $(seq 300); do
  state=$(sinfo -h -n "$HOST" -o %t 2>/dev/null || true)
  case "$state" in idle*|mix*|alloc*) break ;; down*|drain*) scontrol update nodename="$HOST" state=resume 2>/dev/null || true ;; esac
  sleep 0.1
done
case "$state" in
  idle*|mix*|alloc*) ;;
  *) echo "slurm node $HOST is not ready (state '$state'); logs in $DIR/log:" >&2; tail -n 20 "$DIR"/log/*.log >&2; exit 1 ;;
esac

# A fresh slurmctld starts no job for a few seconds: wait for one trivial job, so the tests
# see normal latency.
if [ "$started_ctld" = 1 ]; then
  job=$(sbatch --parsable -o /dev/null -J rhpipe-warmup --wrap true)
  for _ in $(seq 300); do [ -z "$(squeue -h -j "$job" 2>/dev/null)" ] && break; sleep 0.1; done
fi
echo "export SLURM_CONF=$CONF"
