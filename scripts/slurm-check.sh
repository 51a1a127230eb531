#!/usr/bin/env bash
# A real one-node Slurm cluster on this machine, started from a temp folder and torn down after:
#   1. `pipeline --emit slurm` of configs/ci.toml, submitted through its submit.sh, must give the
#      report a local `pipeline` run gives;
#   2. configs/slurm-check.toml is submitted and, mid-run, its train-model task is requeued
#      (`scontrol requeue`: the preemption path) and its train-policy task gets the time-limit
#      warning (`scancel --batch --signal=USR1`: its script checkpoints the job and requeues it);
#      both must resume from their checkpoints and end with the files an uninterrupted run writes.
# Installs Debian's slurm-wlm and munge when missing. Runs as root (through sudo when started
# as another user): slurmd runs the jobs as the user who started it, root here. Stops only the
# daemons it started; leaves nothing outside its temp folder (kept with KEEP=1).
# Binary: $MOPO_REX, else target/release/mopo-rex (built if missing).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
say() { echo "slurm-check [$(date +%T)]: $*"; }
die() {
    say "FAILED: $*" >&2
    exit 1
}

if [ -z "${MOPO_REX:-}" ]; then
    [ -x target/release/mopo-rex ] || cargo build --release --locked
    MOPO_REX=$ROOT/target/release/mopo-rex
fi
export MOPO_REX
if [ "$(id -u)" != 0 ]; then
    command -v sudo >/dev/null || die "slurmd runs the jobs as root here: run as root"
    exec sudo MOPO_REX="$MOPO_REX" KEEP="${KEEP:-0}" bash "$0"
fi
if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v munged >/dev/null; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q >/dev/null
    apt-get install -y -q --no-install-recommends slurm-wlm munge >/dev/null
fi

T=$(mktemp -d /tmp/mopo-rex-slurm.XXXXXX)
export SLURM_CONF=$T/slurm.conf
started=()
teardown() {
    local rc=$?
    if [ -f "$SLURM_CONF" ] && [ -n "$(pgrep -F "$T/slurmctld.pid" 2>/dev/null || true)" ]; then
        scancel --full $(squeue -h -o %A 2>/dev/null | sort -u) 2>/dev/null || true
    fi
    for pidfile in "${started[@]}"; do
        [ -f "$pidfile" ] && kill "$(cat "$pidfile")" 2>/dev/null || true
    done
    # Wait for each daemon to exit (its pid file names it) before removing its folder.
    for pidfile in "${started[@]}"; do
        for _ in $(seq 50); do
            [ -f "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null || break
            sleep 0.2
        done
    done
    if [ "$rc" != 0 ]; then
        for l in "$T"/log/*.log; do
            [ -f "$l" ] && { echo "--- $l (last lines)"; tail -n 20 "$l"; } >&2
        done
    fi
    if [ "${KEEP:-0}" = 1 ]; then say "kept $T"; else rm -rf "$T"; fi
}
trap teardown EXIT
mkdir -p "$T"/{munge,state,spool,log}
chmod 700 "$T/munge"

# A free pair of ports on localhost (a cluster already on this machine keeps its own).
free() { ! (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }
for _ in $(seq 100); do
    port=$((20000 + RANDOM % 20000))
    free "$port" && free $((port + 1)) && break
done

# munge with a key of its own, on its own socket.
dd if=/dev/urandom of="$T/munge/munge.key" bs=1024 count=1 status=none
chmod 400 "$T/munge/munge.key"
started+=("$T/munge/munged.pid")
munged --force --key-file="$T/munge/munge.key" --socket="$T/munge/munge.sock" \
    --pid-file="$T/munge/munged.pid" --seed-file="$T/munge/seed" --log-file="$T/log/munged.log"

cpus=$(nproc)
mem_mb=$(awk '/MemTotal/ { print int($2 / 1024 * 0.9) }' /proc/meminfo)
cat >"$SLURM_CONF" <<EOF
ClusterName=mopo-rex-check
SlurmctldHost=localhost
SlurmctldPort=$port
SlurmdPort=$((port + 1))
AuthType=auth/munge
AuthInfo=socket=$T/munge/munge.sock
CredType=cred/munge
SlurmUser=root
SlurmdUser=root
StateSaveLocation=$T/state
SlurmdSpoolDir=$T/spool
SlurmctldPidFile=$T/slurmctld.pid
SlurmdPidFile=$T/slurmd.pid
SlurmctldLogFile=$T/log/slurmctld.log
SlurmdLogFile=$T/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU_Memory
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
SchedulerType=sched/backfill
JobRequeue=1
KillWait=60
MinJobAge=3600
NodeName=localhost NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=check Nodes=localhost Default=YES MaxTime=INFINITE State=UP
EOF
started+=("$T/slurmd.pid" "$T/slurmctld.pid")
slurmctld -f "$SLURM_CONF"
slurmd -f "$SLURM_CONF" -N localhost
for _ in $(seq 60); do
    sinfo -h -o %t 2>/dev/null | grep -q idle && break
    sleep 1
done
sinfo -h -o %t | grep -q idle || die "the node did not come up idle"
say "cluster up: $cpus CPUs, ${mem_mb} MB, ports $port-$((port + 1)), in $T"

# Job ids of the tasks not yet ended, and the state of every task.
live() { squeue -h -o %i 2>/dev/null; }
states() { squeue -h -t all -o "%i %T" 2>/dev/null; }
# Waits until no task is pending or running (at most $1 s), releasing requeued tasks at once
# (Slurm holds a requeued job back for two minutes).
wait_all() {
    local until=$((SECONDS + $1))
    while [ -n "$(live)" ]; do
        [ "$SECONDS" -lt "$until" ] || die "jobs still queued after $1 s: $(states | tr '\n' ' ')"
        release
        sleep 1
    done
    local bad
    bad=$(states | grep -v " COMPLETED$" || true)
    [ -z "$bad" ] || die "tasks that did not complete: $(echo "$bad" | tr '\n' ' ')"
}
release() {
    squeue -h -t PD -o "%i %r" 2>/dev/null | awk '$2 == "BeginTime" { print $1 }' |
        while read -r j; do scontrol update JobId="$j" StartTime=now 2>/dev/null || true; done
}
# A study folder's files by checksum: everything but what records when, how fast or by which
# process it ran (heartbeats, run.json, locks, logs, event files, Slurm's output), with the
# timing columns (`*_s`, `*_per_s`) cut from metrics.csv and runs.csv and their rows from
# metrics_long.csv.
digest() {
    (cd "$1" && find . -type f ! -name heartbeat ! -name run.json ! -name '*.lock' \
        ! -name '*.log' ! -name '*.args.json' ! -name 'events.out.tfevents*' ! -name 'slurm-*' \
        ! -name metrics.csv ! -name runs.csv ! -name metrics_long.csv -print0 |
        sort -z | xargs -0 sha256sum
    find . \( -name metrics.csv -o -name runs.csv \) | sort | while read -r f; do
        echo "$(untimed <"$f" | sha256sum) $f"
    done
    find . -name metrics_long.csv | sort | while read -r f; do
        echo "$(grep -vE '^([^,]*,){5}[a-z_]*_s,' "$f" | sha256sum) $f"
    done)
}
untimed() {
    awk -F, 'NR == 1 { for (i = 1; i <= NF; i++) keep[i] = $i !~ /_s$/ }
        { s = ""; for (i = 1; i <= NF; i++) if (keep[i]) s = s "," $i; print s }'
}
# Runs study $2 (a config in configs/) in folder $1 with command $3…, then moves the folder to
# $1.$4: both runs of a comparison use one absolute path, which inputs.json records.
in_study() {
    local dir=$1 config=$2 tag=$3
    shift 3
    mkdir -p "$dir"
    cp "configs/$config" "$dir/"
    (cd "$dir" && "$@")
    mv "$dir" "$dir.$tag"
}
same() {
    diff <(digest "$1") <(digest "$2") >"$T/log/$3.diff" ||
        die "$3: files differ ($(head -c 3000 "$T/log/$3.diff"))"
}

# Round 1: the CI study, locally and on the cluster.
say "round 1: configs/ci.toml, locally and through submit.sh"
in_study "$T/ci" ci.toml local \
    sh -c '"$MOPO_REX" pipeline --config ci.toml >"$1" 2>&1' - "$T/log/local-ci.log" ||
    die "the local run failed (see $T/log/local-ci.log)"
mkdir -p "$T/ci" && cp configs/ci.toml "$T/ci/"
(cd "$T/ci" && "$MOPO_REX" pipeline --config ci.toml --emit slurm slurm >/dev/null)
(cd "$T/ci/slurm" && bash submit.sh)
t0=$SECONDS
wait_all 900
say "round 1: every task completed in $((SECONDS - t0)) s"
same "$T/ci.local/runs/ci" "$T/ci/runs/ci" "round 1"
say "round 1: the report and every run file equal the local run's"

# Round 2: requeue a running train-model task and signal a running train-policy task.
say "round 2: configs/slurm-check.toml, uninterrupted locally, interrupted on the cluster"
in_study "$T/check" slurm-check.toml local \
    sh -c '"$MOPO_REX" pipeline --config slurm-check.toml >"$1" 2>&1' - "$T/log/local-check.log" ||
    die "the uninterrupted run failed (see $T/log/local-check.log)"
mkdir -p "$T/check" && cp configs/slurm-check.toml "$T/check/"
cd "$T/check"
"$MOPO_REX" pipeline --config slurm-check.toml --emit slurm slurm >/dev/null
(cd slurm && bash submit.sh) >"$T/log/submit-check.log"
cat "$T/log/submit-check.log"
stage_job() { awk -v s="$1:" '$1 == s { print $2 }' "$T/log/submit-check.log"; }
runs=runs/slurm-check
# Waits for stage $1's task 0 to run with a checkpoint in run folder $2, then interrupts it
# with command $3 (given the task's id).
interrupt() {
    local task
    task="$(stage_job "$1")_0"
    local until=$((SECONDS + 600))
    until [ "$(squeue -h -j "$task" -o %T 2>/dev/null)" = RUNNING ] && [ -f "$2/checkpoint.h5" ]; do
        [ "$SECONDS" -lt "$until" ] || die "$1 task $task never ran with a checkpoint"
        squeue -h -t all -j "$task" -o %T 2>/dev/null | grep -q COMPLETED &&
            die "$1 task $task completed before it could be interrupted"
        release
        sleep 0.2
    done
    say "round 2: $1 task $task is running with a checkpoint: $3"
    $3 "$task"
}
requeue() { scontrol requeue "$1"; }
warn() { scancel --batch --signal=USR1 "$1"; }
interrupt model "$runs/model-mix-vrex-b10-s0" requeue
interrupt policy "$runs/policy-mix-mix-l1-h2-b10-ms0-s0" warn
wait_all 900
for stage in model policy; do
    task="$(stage_job $stage)_0"
    restarts=$(scontrol show job "$task" | sed -n 's/.*Restarts=\([0-9]*\).*/\1/p')
    [ "${restarts:-0}" -ge 1 ] || die "$stage task $task was not requeued (Restarts=$restarts)"
    grep -q -- "--resume" "slurm/slurm-$stage-0.out" ||
        die "$stage task $task did not resume from its checkpoint: $(cat "slurm/slurm-$stage-0.out")"
    say "round 2: $stage task $task requeued $restarts time(s), resumed from its checkpoint"
done
cd "$ROOT"
same "$T/check.local/$runs" "$T/check/$runs" "round 2"
say "round 2: the interrupted runs' files equal the uninterrupted run's"
say "passed"
