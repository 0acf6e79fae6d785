"""The trainer's test helpers: its small shard datasets, a trainer config for them, the command
lines a user types (`python -m training.train`, `accelerate launch -m training.train`) and what
a run folder holds. The session-wide fixtures built from them (`train_dataset`,
`train_overfit_dataset`, `tiny_train_run`) are in conftest.py."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

# a port nobody listens on, for a launcher's rendezvous (tests run in parallel under xdist: a port
# derived from the process id could be the other worker's)
from benchmarks.viewer_screenshot import free_port
from data_fixtures import make_dataset

REPO = Path(__file__).resolve().parents[1]
# One intra-op thread per process: deterministic, and two processes do not fight over two cores.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

# tiny_train_run: 8 steps of 4-step epochs, a checkpoint every 2 steps, the newest 3 kept
TINY_RUN_STEPS, TINY_RUN_CHECKPOINTS = 8, ["step-00000004", "step-00000006", "step-00000008"]


def make_train_dataset(root: Path) -> Path:
    """Six sequences of 10 frames (64x48), two per shard: scenes a, b, c with trajectories
    000 (training) and 001 (held out for validation)."""
    ids = {f"{scene}_{t:03d}": 10 for scene in ("a", "b", "c") for t in range(2)}
    return make_dataset(root, ids, seqs_per_shard=2, H=48, W=64)


def make_overfit_dataset(root: Path) -> Path:
    """Two sequences of exactly 4 frames: with 4 views, no zoom and no jitter every sample of a
    sequence is the same, so a tiny model can memorise them."""
    return make_dataset(root, {"x_000": 4, "y_000": 4}, H=48, W=64)


def write_config(path: Path, dataset: Path, validation: bool = True, **top) -> Path:
    """A trainer config for the small dataset (held-out *_001 sequences as validation)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg = {
        "out": str(path.parent / "run"),
        "seed": 0,
        "max_steps": 6,
        "batch_size": 1,
        "num_workers": 0,
        "save_every": 2,
        "model": {"size": "tiny", "freeze_encoder": False, "freeze_register_token": False},
        "optim": {"lr": 2e-3, "min_lr": 1e-5, "warmup_epochs": 0.0},
        "data": {"sources": [{"name": "syn", "paths": [str(dataset)], "exclude_sequences": ["*_001"],
                              "samples_per_epoch": 4, "num_views": 4, "max_interval": 2}],
                 "buckets": {"resolutions": [[56, 42]], "weights": [1.0], "zoom_px": 4}},
        "val": {"sources": [{"name": "syn_val", "paths": [str(dataset)], "sequences": ["*_001"],
                             "samples_per_epoch": 2, "num_views": 4, "max_interval": 2}],
                "resolution": [56, 42]},
        "logging": {"log_every": 1, "tensorboard": False},
    }
    if not validation:
        cfg["val"] = {"sources": []}
    cfg.update(top)
    path.write_text(yaml.safe_dump(cfg))
    return path


def tiny_run_config(path: Path, dataset: Path) -> Path:
    """The config of `tiny_train_run` (its run folder `path.parent / "run"`): a copy of that run
    next to this file resumes, or reruns, as the same run."""
    return write_config(path, dataset, validation=False, max_steps=TINY_RUN_STEPS, checkpoint={"keep_last": 3})


def train_cmd(config: Path, *overrides: str, processes: int = 1, quiet: bool = True) -> list[str]:
    if processes == 1:
        head = [sys.executable, "-m", "training.train"]
    else:
        head = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", str(processes),
                "--main_process_port", str(free_port()), "-m", "training.train"]
    return head + ["--config", str(config), *(["--quiet"] if quiet else []), *overrides]


def run(cmd, timeout=600):
    return subprocess.run(cmd, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=timeout)


def metrics(out: Path, kind: str = "train") -> list[dict]:
    return [r for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines()) if r["kind"] == kind]


def weights(path: Path):
    """The tensors of a safetensors file, by name."""
    from safetensors.torch import load_file

    return load_file(str(path))
