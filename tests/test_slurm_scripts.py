"""The SLURM scripts' parts that run without a cluster: the dataset comparison `make test-slurm`
relies on (scripts/slurm/check_outputs.py), the checks generate.sh makes before it submits
anything, and that every script parses. The scripts on a real cluster: `make test-slurm`."""
from __future__ import annotations

import importlib.util
import io
import os
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

from data_fixtures import make_dataset
from datagen.shards import SHARD_DIR

REPO = Path(__file__).resolve().parents[1]
SLURM = REPO / "scripts" / "slurm"
SEQUENCES = {"a_000": 3, "b_000": 2, "c_000": 4}


def _check_outputs():
    spec = importlib.util.spec_from_file_location("check_outputs", SLURM / "check_outputs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def rewrite_member(shard: Path, name: str, data: bytes) -> None:
    """Replace one member of a tar shard (same order, same other members)."""
    with tarfile.open(shard) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar if m.isfile()]
    with tarfile.open(shard, "w") as tar:
        for m, payload in members:
            payload = data if m.name == name else payload
            m.size = len(payload)
            tar.addfile(m, io.BytesIO(payload))


def test_datasets_grouped_into_other_shards_are_equal(tmp_path):
    """One sequence per shard against all in two: the same samples, so no difference."""
    check = _check_outputs()
    ref = make_dataset(tmp_path / "ref", SEQUENCES, seqs_per_shard=1)
    merged = make_dataset(tmp_path / "merged", SEQUENCES, seqs_per_shard=2)
    said, problems = check.compare_datasets(ref, merged)
    assert problems == []
    assert "9 in 2 shards" in said[1] and "27 members compared" in said[1]


def test_a_changed_member_and_a_missing_sequence_are_named(tmp_path):
    check = _check_outputs()
    ref = make_dataset(tmp_path / "ref", SEQUENCES, seqs_per_shard=1)
    merged = make_dataset(tmp_path / "merged", SEQUENCES, seqs_per_shard=1)
    shard = merged / SHARD_DIR / "train-000001.tar"  # b_000
    with tarfile.open(shard) as tar:
        depth = tar.extractfile("b_000/000001.depth.npy").read()
    rewrite_member(shard, "b_000/000001.depth.npy", depth[:-1] + bytes([depth[-1] ^ 1]))  # one bit of a float
    said, problems = check.compare_datasets(ref, merged)
    assert problems == [f"{merged}: sample b_000/000001 member depth.npy differs ({len(depth)} bytes, "
                        f"reference {len(depth)})"]
    fewer = make_dataset(tmp_path / "fewer", {"a_000": 3, "b_000": 2}, seqs_per_shard=1)
    _, problems = check.compare_datasets(ref, fewer)
    assert f"{fewer}: sequence c_000 is missing" in problems
    assert sum("is missing" in p for p in problems) == 1 + 4  # the sequence and its 4 samples


def test_cli_exit_codes(tmp_path):
    ref = make_dataset(tmp_path / "ref", SEQUENCES)
    other = make_dataset(tmp_path / "other", SEQUENCES, seed=1)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, str(SLURM / "check_outputs.py")]
    same = subprocess.run(cmd + ["datasets", str(ref), str(ref)], capture_output=True, text=True, env=env)
    assert same.returncode == 0 and "datasets: OK" in same.stdout
    diff = subprocess.run(cmd + ["datasets", str(ref), str(other)], capture_output=True, text=True, env=env)
    assert diff.returncode == 1 and "FAIL" in diff.stderr and "differs" in diff.stderr
    run = subprocess.run(cmd + ["training", str(tmp_path / "no_run"), "--steps", "3"], capture_output=True,
                         text=True, env=env)
    assert run.returncode == 1 and "summary.json: missing" in run.stderr and "model.safetensors: missing" in run.stderr


@pytest.mark.parametrize("script", ["generate.sh", "generate_array.sbatch", "train.sbatch", "test_slurm.sh"])
def test_scripts_parse(script):
    r = subprocess.run(["bash", "-n", str(SLURM / script)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("args, message", [
    (["5"], "NUM_SHARDS 5 exceeds the 4 scene(s)"),
    (["2", "scenes.cont=3"], "Key 'cont' not in 'ScenesConfig'"),
    (["two"], "NUM_SHARDS must be a positive integer"),
])
def test_generate_sh_refuses_before_submitting(tmp_path, args, message):
    """Checked on the submit host, before sbatch is called (there is no sbatch here)."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHON": sys.executable, "PATH": "/usr/bin:/bin"}
    r = subprocess.run(["bash", str(SLURM / "generate.sh"), "configs/datagen/procedural.yaml", str(tmp_path / "d"),
                        *args], cwd=REPO, capture_output=True, text=True, env=env)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert not (tmp_path / "d").exists()


def test_train_sbatch_gives_every_node_its_rank_and_the_same_rendezvous(tmp_path):
    """Two nodes of 8 GPUs, with srun and scontrol stood in for (srun runs its command once per
    node with that node's SLURM_NODEID; the interpreter prints its arguments): the multi-node
    launch that `make test-slurm` (one node) cannot run."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text('#!/bin/bash\nwhile [[ $1 == --* ]]; do echo "srun $1"; shift; done\n'
                                  'for n in 0 1; do SLURM_NODEID=$n "$@"; done\n')
    (bin_dir / "scontrol").write_text('#!/bin/bash\n[ "$1 $2" = "show hostnames" ] && printf "gpu017\\ngpu018\\n"\n')
    (bin_dir / "python").write_text(f'#!/bin/bash\n[ "$1" = -c ] && exec {sys.executable} "$@"\n'
                                    'printf "node %s:" "$SLURM_NODEID"; printf " %s" "$@"; echo\n')
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "PYTHON": str(bin_dir / "python"),
           "SLURM_NNODES": "2", "SLURM_JOB_NODELIST": "gpu[017-018]", "SLURM_JOB_ID": "123456",
           "SLURM_CPUS_PER_TASK": "64"}
    env.pop("PROCS_PER_NODE", None)
    env.pop("MAIN_PORT", None)
    r = subprocess.run(["bash", str(SLURM / "train.sbatch"), "configs/accelerate/8gpu_bf16.yaml",
                        "configs/train/paper.yaml", "data_root=/data", "out=/runs/a b"],
                       cwd=REPO, capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert "2 node(s) gpu[017-018] x 8 process(es) = 16, rendezvous gpu017:32956" in lines[0]
    assert {"srun --ntasks=2", "srun --ntasks-per-node=1", "srun --cpus-per-task=64"} <= set(lines)
    for rank in (0, 1):
        launch = (f"node {rank}: -m accelerate.commands.launch --config_file configs/accelerate/8gpu_bf16.yaml "
                  f"--num_machines 2 --machine_rank {rank} --num_processes 16 --main_process_ip gpu017 "
                  "--main_process_port 32956 -m training.train --config configs/train/paper.yaml data_root=/data "
                  "out=/runs/a b")
        assert launch in lines
