#!/bin/bash
# Training on a SLURM cluster: one `accelerate launch` per node (srun --ntasks-per-node=1), each
# told the rendezvous by the SLURM environment (machine rank = SLURM_NODEID, main process on the
# first host of the allocation, processes = nodes x processes per node). Submit from the
# repository root:
#
#   sbatch [sbatch options] scripts/slurm/train.sbatch ACCELERATE_CONFIG TRAIN_CONFIG [key=value ...]
#   sbatch --nodes=4 --gpus-per-node=8 --cpus-per-task=64 --time=24:00:00 scripts/slurm/train.sbatch \
#       configs/accelerate/8gpu_bf16.yaml configs/train/paper.yaml data_root=/data \
#       init=/weights/pi3/model.safetensors out=/runs/paper
#
# Processes per node: PROCS_PER_NODE, else the accelerate config's num_processes / num_machines
# (8gpu_bf16.yaml: 8). Rendezvous port: MAIN_PORT (default 29500 + job id % 10000). PYTHON: the
# interpreter of the environment the project is installed in (default python3).
#
# Requeue: SLURM sends SIGUSR1 to this script 300 s before the time limit (--signal below) and the
# script requeues the job; a job is also requeued after a node failure or preemption
# (--requeue). The requeued job starts this script again with the same arguments, and the
# trainer, given the same `out`, resumes from the newest complete checkpoint there. The requeue
# sends the job's processes SIGTERM: the trainer finishes its step, checkpoints it and exits 143
# (nothing is computed twice if the cluster's KillWait covers a step and a checkpoint write).
# A finished run that is started again exits 0 at once ("already complete").
# The log is appended to (--open-mode=append), one header line per start.
#SBATCH --job-name=slamformer-train
#SBATCH --ntasks-per-node=1
#SBATCH --requeue
#SBATCH --signal=B:USR1@300
#SBATCH --open-mode=append
#SBATCH --output=slurm-%x-%j.out
set -uo pipefail

if [ $# -lt 2 ]; then
    echo "usage: sbatch $0 ACCELERATE_CONFIG TRAIN_CONFIG [key=value ...]" >&2
    exit 2
fi
export ACCELERATE_CONFIG=$1 TRAIN_CONFIG=$2
shift 2
export PYTHON=${PYTHON:-python3}
for f in "$ACCELERATE_CONFIG" "$TRAIN_CONFIG"; do
    [ -f "$f" ] || { echo "train.sbatch: no such file: $f (submit from the repository root)" >&2; exit 2; }
done

per_node=${PROCS_PER_NODE:-$("$PYTHON" -c '
import sys, yaml
c = yaml.safe_load(open(sys.argv[1])) or {}
print(max(int(c.get("num_processes", 1)) // max(int(c.get("num_machines", 1)), 1), 1))' "$ACCELERATE_CONFIG")} || exit 2
nodes=${SLURM_NNODES:-1}
export NUM_MACHINES=$nodes
export NUM_PROCESSES=$((nodes * per_node))
export MAIN_IP=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
export MAIN_PORT=${MAIN_PORT:-$((29500 + SLURM_JOB_ID % 10000))}
echo "train job $SLURM_JOB_ID, start $((${SLURM_RESTART_COUNT:-0} + 1)) (restart count ${SLURM_RESTART_COUNT:-0})," \
     "$(date '+%F %T'): $nodes node(s) $SLURM_JOB_NODELIST x $per_node process(es) = $NUM_PROCESSES," \
     "rendezvous $MAIN_IP:$MAIN_PORT; $TRAIN_CONFIG $*"

requeue() {
    echo "train job $SLURM_JOB_ID: SIGUSR1 (the time limit is near): requeueing; the next start resumes from the last checkpoint"
    scontrol requeue "$SLURM_JOB_ID"
}
trap requeue USR1

# One task per node; SLURM_NODEID is that node's index in the allocation (0 = the main process's).
srun --ntasks="$nodes" --ntasks-per-node=1 --cpus-per-task="${SLURM_CPUS_PER_TASK:-1}" --kill-on-bad-exit=1 \
    bash -c 'exec "$PYTHON" -m accelerate.commands.launch --config_file "$ACCELERATE_CONFIG" \
        --num_machines "$NUM_MACHINES" --machine_rank "$SLURM_NODEID" --num_processes "$NUM_PROCESSES" \
        --main_process_ip "$MAIN_IP" --main_process_port "$MAIN_PORT" \
        -m training.train --config "$TRAIN_CONFIG" "$@"' train "$@" &
srun_pid=$!
# `wait` returns early when a trapped signal arrives: wait again until srun itself has ended.
while :; do
    wait "$srun_pid"
    rc=$?
    [ "$rc" -gt 128 ] && kill -0 "$srun_pid" 2>/dev/null && continue
    break
done
echo "train job $SLURM_JOB_ID: srun exited with $rc"
exit "$rc"
