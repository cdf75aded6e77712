#!/usr/bin/env bash
# A single-node Slurm cluster on this host, for the Slurm tests (tests/test_slurm.py).
#
#   .ci/slurm_setup.sh          install (apt-get, if missing), configure and start it
#   .ci/slurm_setup.sh --stop   stop the daemons this script started
#
# Debian's slurm-wlm and munge. The config, state, logs and pid files live in
# $NFWM_SLURM_DIR (default /var/tmp/nfwm-slurm) so an existing /etc/slurm is never
# touched; clients find the cluster through SLURM_CONF, which the last line of the
# output prints as SLURM_CONF=<path> (the tests read it). The node gets the cores of
# `nproc` and 90% of the memory `free` reports (slurmd drains a node that claims
# more than it has). There is no accounting database: `sacct` does not work, and
# nfwm's Slurm executor falls back on squeue for that.
#
# Needs root (the daemons and apt-get). Exit status 0: the node is idle and takes
# jobs; 3: Slurm cannot be started here, with the reason on the last line of stderr.
set -euo pipefail

DIR=${NFWM_SLURM_DIR:-/var/tmp/nfwm-slurm}
CONF=$DIR/slurm.conf
CTLD_PORT=${NFWM_SLURMCTLD_PORT:-6817}
SLURMD_PORT=${NFWM_SLURMD_PORT:-6818}
export SLURM_CONF=$CONF

cannot() { echo "slurm_setup: cannot start Slurm: $*" >&2; exit 3; }
alive() { [[ -f $1 ]] && kill -0 "$(cat "$1")" 2>/dev/null; }

if [[ ${1:-} == --stop ]]; then
    for name in slurmd slurmctld; do
        if alive "$DIR/$name.pid"; then
            kill "$(cat "$DIR/$name.pid")" && echo "stopped $name"
        fi
    done
    if alive "$DIR/munged.pid"; then
        kill "$(cat "$DIR/munged.pid")" && echo "stopped munged"
    fi
    exit 0
fi

[[ $(id -u) -eq 0 ]] || cannot "needs root to install and start the daemons (running as $(id -un))"

# Already up from an earlier call: nothing to do.
if alive "$DIR/slurmctld.pid" && alive "$DIR/slurmd.pid" \
    && timeout 10 sinfo -h -N -o %t 2>/dev/null | grep -qx idle; then
    echo "slurm_setup: already running"
    echo "SLURM_CONF=$CONF"
    exit 0
fi

mkdir -p "$DIR"

# 1. Packages.
if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null \
    || ! command -v munged >/dev/null || ! command -v sbatch >/dev/null; then
    command -v apt-get >/dev/null || cannot "slurm-wlm and munge are not installed and there is no apt-get"
    echo "slurm_setup: installing slurm-wlm and munge with apt-get"
    export DEBIAN_FRONTEND=noninteractive
    if ! apt-get install -y -q --no-install-recommends slurm-wlm munge >"$DIR/apt.log" 2>&1; then
        apt-get update -q >>"$DIR/apt.log" 2>&1 || cannot "apt-get update failed (see $DIR.apt.log)"
        apt-get install -y -q --no-install-recommends slurm-wlm munge >>"$DIR/apt.log" 2>&1 \
            || cannot "apt-get install slurm-wlm munge failed (see $DIR.apt.log)"
    fi
fi

mkdir -p "$DIR/state" "$DIR/spool"

# 2. Munge: the key the package made, or a new one; munged runs as its own user.
id munge >/dev/null 2>&1 || cannot "the munge user does not exist (is the munge package installed?)"
mkdir -p /etc/munge /run/munge /var/lib/munge /var/log/munge
if [[ ! -s /etc/munge/munge.key ]]; then
    if command -v mungekey >/dev/null; then mungekey --create --keyfile=/etc/munge/munge.key --force
    else dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 status=none; fi
fi
chown munge:munge /etc/munge /etc/munge/munge.key /run/munge /var/lib/munge /var/log/munge
chmod 0700 /etc/munge /var/lib/munge /var/log/munge
chmod 0400 /etc/munge/munge.key
chmod 0755 /run/munge
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
    runuser -u munge -- /usr/sbin/munged --pid-file=/run/munge/munged.pid >"$DIR/munged.out" 2>&1 \
        || cannot "munged failed to start: $(tail -1 "$DIR/munged.out")"
    cp /run/munge/munged.pid "$DIR/munged.pid"
    for _ in $(seq 50); do munge -n 2>/dev/null | unmunge >/dev/null 2>&1 && break; sleep 0.1; done
    munge -n | unmunge >/dev/null 2>&1 || cannot "munged started but credentials do not verify"
fi

# 3. slurm.conf for this host.
HOST=$(hostname -s)
CPUS=$(nproc)
MEM_MB=$(free -m | awk '/^Mem:/ {print int($2 * 0.9)}')
ADDR=$(getent hosts "$HOST" | awk '{print $1; exit}')
ADDR=${ADDR:-127.0.0.1}
cat >"$CONF" <<EOF
# Written by .ci/slurm_setup.sh: a single-node test cluster on $HOST.
ClusterName=nfwm-test
SlurmctldHost=$HOST($ADDR)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
# A killed job's credential is revoked for cred_expire seconds, and Slurm holds a requeued
# job that long (default 120 s); 10 s lets the requeue test run in seconds.
AuthInfo=cred_expire=10
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/slurmctld.log
SlurmdLogFile=$DIR/slurmd.log
# No cgroups (containers rarely have a writable cgroup tree): track processes by parentage.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SwitchType=switch/none
SchedulerType=sched/backfill
# Scheduling passes every few seconds rather than every 30-60 s: a requeued job restarts soon.
SchedulerParameters=sched_interval=2,bf_interval=2
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
ReturnToService=2
# Short timeouts: a test should not wait half a minute for a killed step.
KillWait=5
MinJobAge=60
InactiveLimit=0
SlurmctldTimeout=30
SlurmdTimeout=30
NodeName=$HOST NodeAddr=$ADDR CPUs=$CPUS RealMemory=$MEM_MB State=UNKNOWN
PartitionName=debug Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF

# 4. The daemons, from a clean state.
for name in slurmd slurmctld; do
    if alive "$DIR/$name.pid"; then kill "$(cat "$DIR/$name.pid")"; sleep 1; fi
done
rm -rf "${DIR:?}/state/"* "${DIR:?}/spool/"*
slurmctld -f "$CONF" -c -i >"$DIR/slurmctld.out" 2>&1 \
    || cannot "slurmctld failed to start: $(tail -1 "$DIR/slurmctld.log" 2>/dev/null || tail -1 "$DIR/slurmctld.out")"
slurmd -f "$CONF" >"$DIR/slurmd.out" 2>&1 \
    || cannot "slurmd failed to start: $(tail -1 "$DIR/slurmd.log" 2>/dev/null || tail -1 "$DIR/slurmd.out")"

# 5. Wait until the node is idle.
state=unknown
for _ in $(seq 60); do
    state=$(timeout 5 sinfo -h -N -o %t 2>/dev/null | head -1 || true)
    [[ $state == idle ]] && break
    if [[ $state == down* || $state == drain* ]]; then
        scontrol update NodeName="$HOST" State=RESUME >/dev/null 2>&1 || true
    fi
    sleep 1
done
[[ $state == idle ]] || cannot "the node did not become idle (state: ${state:-none}; see $DIR/slurmctld.log and $DIR/slurmd.log)"
echo "slurm_setup: node $HOST idle with $CPUS CPUs and $MEM_MB MB"
echo "SLURM_CONF=$CONF"
