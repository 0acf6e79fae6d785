#!/bin/bash
# `make test-slurm`: the SLURM scripts on a real, single-node SLURM cluster started here.
#
# 1. installs slurm-wlm and munge from the distribution (apt-get) when sbatch or the daemons are
#    absent; needs root (or sudo);
# 2. starts munged, slurmctld and slurmd of its own (a fresh munge key, a slurm.conf for this
#    host's real CPUs and memory, its own ports, state and logs, all in a temporary folder;
#    no cgroups), whatever else runs on the machine;
# 3. submits scripts/slurm/generate.sh on the procedural default with small overrides (an array
#    of 4 generate tasks, then merge + validate), and scripts/slurm/train.sbatch after it
#    (configs/train/tiny.yaml, 2 CPU processes, a few tiny steps, on the merged dataset), while
#    one uninterrupted `datagen generate` of the same config runs beside them as the reference;
# 4. once the first checkpoint is written, sends the training job's batch script SIGUSR1 (what
#    its --signal=B:USR1@300 makes SLURM send before the time limit), so the job requeues itself
#    and has to resume;
# 5. checks: every job completed; the 4 tasks split the sequences between them; the merged
#    dataset equals the reference (the same sequences, every sample's members byte-identical);
#    the training job started twice, the second start resumed from a checkpoint (not step 0),
#    the run finished its steps and its model.safetensors loads with load_pretrained;
# 6. stops the jobs and exactly the daemons it started (also on failure or Ctrl-C).
#
# Exit 0 when everything holds, 1 naming the first check that failed (the logs are then kept
# and their tails printed). PYTHON: the interpreter with the project installed (default
# .venv/bin/python); KEEP=1 keeps the temporary folder also after a success.
set -euo pipefail

REPO=$(cd "$(dirname "$0")/../.." && pwd)
cd "$REPO"
PYTHON=${PYTHON:-$REPO/.venv/bin/python}
export PYTHON
export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"  # this checkout's code, also in the jobs
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
export PATH="$PATH:/usr/sbin:/sbin"
T0=$(date +%s)
NUM_TASKS=4
TRAIN_STEPS=8
TRAIN_PROCESSES=2
TIMEOUT_S=${TIMEOUT_S:-1500}

say() { echo "[test-slurm +$(($(date +%s) - T0))s] $*"; }
fail() {
    echo "test-slurm: FAILED: $*" >&2
    exit 1
}

[ -x "$PYTHON" ] || command -v "$PYTHON" >/dev/null || fail "no Python at $PYTHON (set PYTHON=... or run make setup)"
if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null || fail "needs root: it installs SLURM when absent and starts slurmd (run it as root)"
    exec sudo --preserve-env=PYTHON,PYTHONPATH,KEEP,TIMEOUT_S "$0" "$@"
fi

# ------------------------------------------------------------------ 1. SLURM installed
missing=()
for cmd in sbatch srun squeue scontrol scancel sinfo slurmctld slurmd munged; do
    command -v "$cmd" >/dev/null || missing+=("$cmd")
done
if [ ${#missing[@]} -gt 0 ]; then
    command -v apt-get >/dev/null || fail "SLURM is not installed (${missing[*]} absent) and there is no apt-get: install slurm-wlm and munge"
    say "installing slurm-wlm and munge with apt-get (${missing[*]} absent)"
    apt-get update -q >/dev/null || fail "apt-get update failed"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends slurm-wlm munge >/dev/null \
        || fail "apt-get install slurm-wlm munge failed"
fi

# ------------------------------------------------------------------ 2. the cluster
WORK=$(mktemp -d "${TMPDIR:-/tmp}/slamformer-test-slurm.XXXXXX")
chmod 755 "$WORK"  # munged wants every directory above its socket searchable by all
mkdir -p "$WORK/etc" "$WORK/munge" "$WORK/state" "$WORK/spool" "$WORK/log" "$WORK/logs"
MUNGED_PID='' SLURMCTLD_PID='' SLURMD_PID='' REF_PID=''
JOBS=()

stop_pid() {  # name pid: SIGTERM, then SIGKILL after 20 s
    local name=$1 pid=$2 i
    [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null || return 0
    kill -TERM "$pid" 2>/dev/null || true
    for i in $(seq 1 40); do
        kill -0 "$pid" 2>/dev/null || break
        sleep 0.5
    done
    if kill -0 "$pid" 2>/dev/null; then
        kill -KILL "$pid" 2>/dev/null || true
        echo "[test-slurm] $name (pid $pid) did not stop on SIGTERM: killed"
    fi
    wait "$pid" 2>/dev/null || true
    echo "[test-slurm] stopped $name (pid $pid)"
}

cleanup() {
    local rc=$? pid pids=()
    set +e
    trap - EXIT INT TERM
    if [ ${#JOBS[@]} -gt 0 ] && [ -n "$SLURMCTLD_PID" ] && kill -0 "$SLURMCTLD_PID" 2>/dev/null; then
        if [ -n "$(squeue -h -j "$(IFS=,; echo "${JOBS[*]}")" 2>/dev/null)" ]; then
            echo "[test-slurm] cancelling jobs ${JOBS[*]}"
            scancel "${JOBS[@]}" 2>/dev/null
            for _ in $(seq 1 30); do
                [ -z "$(squeue -h -j "$(IFS=,; echo "${JOBS[*]}")" 2>/dev/null)" ] && break
                sleep 1
            done
        fi
    fi
    stop_pid "reference datagen generate" "$REF_PID"
    stop_pid slurmd "$SLURMD_PID"
    stop_pid slurmctld "$SLURMCTLD_PID"
    stop_pid munged "$MUNGED_PID"
    # Anything still running under this cluster (a job step that outlived slurmd): its
    # environment names this test's slurm.conf, so it is ours (unset here first, or the
    # commands of this very scan would carry it too).
    unset SLURM_CONF
    for pid in $(grep -lszFx "SLURM_CONF=$WORK/etc/slurm.conf" /proc/[0-9]*/environ | cut -d/ -f3); do
        [ "$pid" != $$ ] && pids+=("$pid")
    done
    if [ ${#pids[@]} -gt 0 ]; then
        echo "[test-slurm] stopping leftover processes of this cluster: ${pids[*]}"
        kill -TERM "${pids[@]}" 2>/dev/null
        sleep 2
        kill -KILL "${pids[@]}" 2>/dev/null
    fi
    if [ "$rc" -ne 0 ]; then
        for f in "$WORK"/logs/*.out "$WORK"/log/*.log "$WORK"/log/*.out; do
            [ -s "$f" ] || continue
            echo "----- tail of $f"
            tail -n 25 "$f" | tr '\r' '\n' | tail -n 25
        done
        echo "test-slurm: logs and outputs kept in $WORK" >&2
    elif [ -n "${KEEP:-}" ]; then
        echo "[test-slurm] outputs kept in $WORK"
    else
        rm -rf "$WORK"
    fi
    exit "$rc"
}
trap cleanup EXIT
trap 'echo "test-slurm: interrupted" >&2; exit 130' INT TERM

free_port() {
    "$PYTHON" -c 'import socket; s = socket.socket(); s.bind(("", 0)); print(s.getsockname()[1])'
}
HOST=$(hostname -s)
# This machine as slurmd sees it (CPUs, sockets, cores, threads, memory), under this host's name.
NODE=$(slurmd -C | head -n 1 | sed "s/^NodeName=[^ ]*/NodeName=$HOST NodeAddr=127.0.0.1/")
[[ $NODE == NodeName=*CPUs=* ]] || fail "slurmd -C did not describe this machine: $NODE"
export SLURM_CONF="$WORK/etc/slurm.conf"
cat >"$SLURM_CONF" <<EOF
# written by scripts/slurm/test_slurm.sh: a single-node cluster on this machine, for the test only
ClusterName=slamformer-test
SlurmctldHost=$HOST(127.0.0.1)
SlurmctldPort=$(free_port)
SlurmdPort=$(free_port)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
# cred_expire: a requeued job waits this long before it starts again (default 120 s)
AuthInfo=socket=$WORK/munge/munge.socket,cred_expire=10
StateSaveLocation=$WORK/state
SlurmdSpoolDir=$WORK/spool
SlurmctldPidFile=$WORK/slurmctld.pid
SlurmdPidFile=$WORK/slurmd.pid
SlurmctldLogFile=$WORK/log/slurmctld.log
SlurmdLogFile=$WORK/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
# in a container: no cgroups, no accounting
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SwitchType=switch/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
# look for startable jobs every 5 s (default 30 s): a requeued job starts soon after cred_expire
SchedulerParameters=bf_interval=5
MailProg=/bin/true
ReturnToService=2
# finished jobs stay visible to scontrol for the checks
MinJobAge=3600
KillWait=5
$NODE State=UNKNOWN
PartitionName=test Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
say "$(slurmctld -V), $(munged --version 2>&1 | head -n 1); cluster config $SLURM_CONF: $NODE"

head -c 1024 /dev/urandom >"$WORK/munge/munge.key"
chmod 400 "$WORK/munge/munge.key"
# Each daemon in a session of its own (setsid): a Ctrl-C in the terminal reaches this script, which
# cancels the jobs while slurmctld is still up and then stops the daemons itself.
setsid munged --foreground --socket="$WORK/munge/munge.socket" --key-file="$WORK/munge/munge.key" \
    --pid-file="$WORK/munge/munged.pid" --seed-file="$WORK/munge/munged.seed" \
    --log-file="$WORK/log/munged.log" >"$WORK/log/munged.out" 2>&1 &
MUNGED_PID=$!
for _ in $(seq 1 50); do [ -S "$WORK/munge/munge.socket" ] && break; sleep 0.2; done
[ -S "$WORK/munge/munge.socket" ] || fail "munged did not start (see $WORK/log/munged.out)"
setsid slurmctld -D -c -f "$SLURM_CONF" >"$WORK/log/slurmctld.out" 2>&1 &
SLURMCTLD_PID=$!
setsid slurmd -D -f "$SLURM_CONF" >"$WORK/log/slurmd.out" 2>&1 &
SLURMD_PID=$!
say "started munged (pid $MUNGED_PID), slurmctld (pid $SLURMCTLD_PID), slurmd (pid $SLURMD_PID)"
state=''
for _ in $(seq 1 60); do
    kill -0 "$SLURMCTLD_PID" 2>/dev/null || fail "slurmctld exited (see $WORK/log/slurmctld.log)"
    kill -0 "$SLURMD_PID" 2>/dev/null || fail "slurmd exited (see $WORK/log/slurmd.log)"
    state=$(sinfo -h -n "$HOST" -o %T 2>/dev/null || true)
    [ "$state" = idle ] && break
    sleep 1
done
[ "$state" = idle ] || fail "node $HOST is not idle after 60 s (state '${state}')"
say "node $HOST is up: $(sinfo -h -N -n "$HOST" -o '%N %T, %c CPUs, %m MB')"

# ------------------------------------------------------------------ 3. the jobs
DATAGEN_CONFIG=configs/datagen/procedural.yaml
DATAGEN_OVERRIDES=(render.width=64 render.height=48 trajectory.step_m=0.05 trajectory.keyframe_translation_m=0.25
                   trajectory.keyframe_rotation_deg=20 start_goal.max_geodesic_m=12 start_goal.candidates=200)
ids=$(LOG_DIR="$WORK/logs" scripts/slurm/generate.sh "$DATAGEN_CONFIG" "$WORK/dataset" "$NUM_TASKS" \
      "${DATAGEN_OVERRIDES[@]}") || fail "scripts/slurm/generate.sh could not submit"
read -r ARRAY_ID MERGE_ID <<<"$ids"
JOBS+=("$ARRAY_ID" "$MERGE_ID")
TRAIN_OVERRIDES=("out=$WORK/train" "data.sources.0.paths=[$WORK/dataset]" "val.sources.0.paths=[$WORK/dataset]"
                 "max_steps=$TRAIN_STEPS" save_every=2 eval_every=0 num_workers=0 logging.tensorboard=false
                 "data.buckets.resolutions=[[56,42]]" "data.buckets.weights=[1.0]" "val.resolution=[56,42]"
                 data.sources.0.num_views=4 val.sources.0.num_views=4 data.sources.0.samples_per_epoch=8)
TRAIN_ID=$(sbatch --parsable --dependency="afterok:$MERGE_ID" --kill-on-invalid-dep=yes \
           --nodes=1 --cpus-per-task="$TRAIN_PROCESSES" --output="$WORK/logs/train-%j.out" \
           scripts/slurm/train.sbatch configs/accelerate/cpu_2proc.yaml configs/train/tiny.yaml "${TRAIN_OVERRIDES[@]}") \
    || fail "sbatch scripts/slurm/train.sbatch failed"
TRAIN_ID=${TRAIN_ID%%;*}
JOBS+=("$TRAIN_ID")
say "submitted: generation array job $ARRAY_ID ($NUM_TASKS tasks), merge + validate job $MERGE_ID after it," \
    "training job $TRAIN_ID ($TRAIN_PROCESSES processes, $TRAIN_STEPS steps) after that"

say "reference: one uninterrupted 'datagen generate' of the same config, beside the jobs"
nice -n 5 "$PYTHON" -m datagen generate --config "$DATAGEN_CONFIG" "out=$WORK/reference" "${DATAGEN_OVERRIDES[@]}" \
    --quiet >"$WORK/logs/reference.out" 2>&1 &
REF_PID=$!

job_lines() { scontrol show job -o "$1" 2>/dev/null || true; }
field() { grep -o "\b$1=[^ ]*" | cut -d= -f2-; }
in_queue() { [ -n "$(squeue -h -j "$1" 2>/dev/null)" ]; }
wait_gone() {  # job id, what: until the job (all its array tasks) left the queue
    while in_queue "$1"; do
        [ $(($(date +%s) - T0)) -lt "$TIMEOUT_S" ] || fail "$2 (job $1) still in the queue after ${TIMEOUT_S}s"
        sleep 2
    done
}
check_completed() {  # job id, what, expected number of lines (array tasks)
    local lines n bad
    lines=$(job_lines "$1")
    n=$(grep -c . <<<"$lines" || true)
    [ "$n" -eq "$3" ] || fail "$2 (job $1): scontrol shows $n job record(s), expected $3"
    bad=$(grep -v 'JobState=COMPLETED .*ExitCode=0:0' <<<"$lines" || true)
    [ -z "$bad" ] || fail "$2 (job $1) did not complete: $(field JobId <<<"$bad" | tr '\n' ' ')" \
        "$(field JobState <<<"$bad" | tr '\n' ' ') exit $(field ExitCode <<<"$bad" | tr '\n' ' ')"
}

# ------------------------------------------------------------------ 4. requeue the training job
ckpt=''
while [ -z "$ckpt" ]; do
    ckpt=$(ls -d "$WORK"/train/checkpoints/step-*/COMPLETE 2>/dev/null | head -n 1 || true)
    [ -n "$ckpt" ] && break
    in_queue "$TRAIN_ID" || fail "training job $TRAIN_ID left the queue before writing a checkpoint" \
        "($(job_lines "$TRAIN_ID" | field JobState))"
    [ $(($(date +%s) - T0)) -lt "$TIMEOUT_S" ] || fail "no training checkpoint after ${TIMEOUT_S}s"
    sleep 1
done
say "first checkpoint $(basename "$(dirname "$ckpt")") written: sending the training job's batch script SIGUSR1" \
    "(as --signal=B:USR1@300 does before the time limit)"
scancel --batch --signal=USR1 "$TRAIN_ID" || fail "scancel --batch --signal=USR1 $TRAIN_ID failed"

# ------------------------------------------------------------------ 5. the checks
wait "$REF_PID" && ref_rc=0 || ref_rc=$?
REF_PID=''
[ "$ref_rc" -eq 0 ] || fail "the reference 'datagen generate' exited with $ref_rc (see $WORK/logs/reference.out)"
say "reference generate finished"
wait_gone "$ARRAY_ID" "the generation array"
check_completed "$ARRAY_ID" "the generation array" "$NUM_TASKS"
split=$(cat "$WORK"/logs/generate-"${ARRAY_ID}"_*.out | grep -o '[0-9]* sequences to generate here' | cut -d' ' -f1 || true)
[ "$(grep -c . <<<"$split")" -eq "$NUM_TASKS" ] || fail "not every array task logged what it generated: '$split'"
planned=$(grep -o '"planned_sequences": [0-9]*' "$WORK/reference/manifest.json" | grep -o '[0-9]*$')
total=0
for n in $split; do total=$((total + n)); done
[ "$total" -eq "$planned" ] && ! grep -qx 0 <<<"$split" \
    || fail "the $NUM_TASKS tasks did not split the $planned sequences between them: $(tr '\n' ' ' <<<"$split")"
say "ok: the $NUM_TASKS array tasks completed, generating $(paste -sd' ' <<<"$split") of the $planned sequences"
wait_gone "$MERGE_ID" "the merge + validate job"
check_completed "$MERGE_ID" "the merge + validate job" 1
grep -q "$WORK/dataset: OK" "$WORK/logs/merge-$MERGE_ID.out" || fail "validate did not say OK (merge-$MERGE_ID.out)"
grep -q "$WORK/dataset: complete" "$WORK/logs/merge-$MERGE_ID.out" || fail "the merged manifest is not complete"
say "ok: merge + validate job completed: $(grep "$WORK/dataset: .*sequences, " "$WORK/logs/merge-$MERGE_ID.out" | head -n 1)"
say "comparing the merged dataset with the reference"
"$PYTHON" scripts/slurm/check_outputs.py datasets "$WORK/reference" "$WORK/dataset" \
    || fail "the merged dataset differs from one uninterrupted generate"

wait_gone "$TRAIN_ID" "the training job"
check_completed "$TRAIN_ID" "the training job" 1
restarts=$(job_lines "$TRAIN_ID" | field Restarts)
[ "$restarts" = 1 ] || fail "the training job was started $((restarts + 1)) time(s), expected 2 (one requeue)"
log="$WORK/logs/train-$TRAIN_ID.out"
grep -q 'SIGUSR1 (the time limit is near): requeueing' "$log" || fail "the batch script did not requeue on SIGUSR1 ($log)"
starts=$(grep -c "^train job $TRAIN_ID, start " "$log" || true)
[ "$starts" -eq 2 ] || fail "the training log shows $starts start(s), expected 2 ($log)"
resumed=$(grep -o 'resuming from [^ ]* (step [0-9]*' "$log" | tail -n 1 || true)
resumed_step=$(grep -o '[0-9]*$' <<<"$resumed" || true)
[ -n "$resumed_step" ] && [ "$resumed_step" -gt 0 ] \
    || fail "the requeued training did not resume from a checkpoint ($log has no 'resuming from ... (step N' with N > 0)"
grep -q "done: $TRAIN_STEPS steps" "$log" || fail "the training log does not say 'done: $TRAIN_STEPS steps' ($log)"
say "ok: training job completed after one requeue; its second start resumed at step $resumed_step (not 0):" \
    "'${resumed})'; the log ends '$(grep -o "done: $TRAIN_STEPS steps, loss [^;]*" "$log" | tail -n 1)'"
"$PYTHON" scripts/slurm/check_outputs.py training "$WORK/train" --steps "$TRAIN_STEPS" --processes "$TRAIN_PROCESSES" \
    || fail "the training run did not finish"

say "PASSED: the generation array merged into a dataset identical to one generate; training ran, was requeued," \
    "resumed and finished ($(($(date +%s) - T0)) s)"
