#!/bin/bash
# Submit a dataset generation to SLURM: an array of NUM_SHARDS generate tasks
# (scripts/slurm/generate_array.sbatch) and, once every task succeeded, one merge + validate job.
# Run it from the repository root:
#
#   scripts/slurm/generate.sh CONFIG OUT NUM_SHARDS [key=value ...]
#   scripts/slurm/generate.sh configs/datagen/hm3d.yaml /data/hm3d 16 scenes.root=/datasets/hm3d
#
# NUM_SHARDS is at most the number of scenes (each task generates whole scenes). PYTHON: the
# interpreter with the project installed (default python3), also used by the jobs.
# Prints the two job ids on stdout ("ARRAY_JOB_ID MERGE_JOB_ID"), what it submitted on stderr.
# Options for both jobs come from sbatch's own environment variables (SBATCH_PARTITION,
# SBATCH_ACCOUNT, SBATCH_TIMELIMIT, ...); for the array tasks alone GENERATE_SBATCH_ARGS (e.g.
# "--cpus-per-task=4 --mem=16G": 4 workers per task). Logs go to LOG_DIR (default
# ./slurm-logs). If a task fails the merge job is cancelled (its dependency can never be met):
# resubmit the failed tasks with `sbatch --array=<i,...> --export=ALL,NUM_SHARDS=N
# scripts/slurm/generate_array.sbatch CONFIG OUT ...` (they resume), then the merge job with the
# same script without --array.
set -euo pipefail

if [ $# -lt 3 ]; then
    sed -n '2,/^set /{/^#/p}' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
fi
config=$1 out=$2 num_shards=$3
shift 3
case $num_shards in
    '' | *[!0-9]* | 0) echo "generate.sh: NUM_SHARDS must be a positive integer, got '$num_shards'" >&2; exit 2 ;;
esac
[ -f "$config" ] || { echo "generate.sh: no config file $config" >&2; exit 2; }
PYTHON=${PYTHON:-python3}
# The config is loaded here, before anything is submitted: a bad key fails now, not in N tasks;
# and task i generates scenes i, i + N, ...: a task without a scene would fail (datagen generate
# exits 1 when it has no sequence to show), so N may not exceed the number of scenes.
num_scenes=$("$PYTHON" -c '
import sys
from datagen.config import DatagenConfig, check_config
from datagen.sources import list_scenes
from slamformer.core.config import ConfigError, load_config
try:
    cfg = load_config(DatagenConfig, sys.argv[1], sys.argv[2:])
    check_config(cfg)
    print(len(list_scenes(cfg)))
except (ConfigError, ValueError, OSError) as exc:
    sys.exit(f"generate.sh: {exc}")' "$config" "out=$out" "$@") || exit 2
if [ "$num_shards" -gt "$num_scenes" ]; then
    echo "generate.sh: NUM_SHARDS $num_shards exceeds the $num_scenes scene(s) of $config: use at most $num_scenes tasks" >&2
    exit 2
fi
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "${LOG_DIR:-slurm-logs}"
log_dir=$(cd "${LOG_DIR:-slurm-logs}" && pwd)

# shellcheck disable=SC2086  # GENERATE_SBATCH_ARGS is a list of options
array_id=$(sbatch --parsable --array="0-$((num_shards - 1))" --export="ALL,NUM_SHARDS=$num_shards" \
    --output="$log_dir/generate-%A_%a.out" ${GENERATE_SBATCH_ARGS:-} \
    "$here/generate_array.sbatch" "$config" "$out" "$@")
array_id=${array_id%%;*}  # "id;cluster" on a multi-cluster setup
merge_id=$(sbatch --parsable --job-name=datagen-merge --dependency="afterok:$array_id" --kill-on-invalid-dep=yes \
    --output="$log_dir/merge-%j.out" "$here/generate_array.sbatch" "$config" "$out")
merge_id=${merge_id%%;*}
echo "submitted: generation array job $array_id ($num_shards tasks, logs $log_dir/generate-${array_id}_<task>.out)," \
     "merge + validate job $merge_id once they all succeed ($log_dir/merge-$merge_id.out)" >&2
echo "$array_id $merge_id"
