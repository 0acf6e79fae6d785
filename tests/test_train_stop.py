"""SIGTERM to the whole run (as SLURM signals every process of a job before its time limit or
on pre-emption; DataLoader workers included): the trainer finishes the step it is in, writes a
checkpoint of it, exits 143 with one line, and a rerun resumes there and ends with the weights of
an uninterrupted run."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest
import torch
from safetensors.torch import load_file

from test_train import ENV, REPO, dataset, metrics, run, train_cmd, write_config  # noqa: F401 (dataset: the fixture)

STEPS = 8


@pytest.mark.slow
def test_sigterm_checkpoints_the_step_reached_and_the_rerun_ends_exact(tmp_path, dataset):
    # Checkpoints only at the end (save_every > steps): the one written on the signal is the
    # only thing a resume can start from. One loader worker, which gets the signal too.
    common = dict(validation=False, max_steps=STEPS, save_every=100, num_workers=1)
    ref = write_config(tmp_path / "ref" / "cfg.yaml", dataset, **common)
    r = run(train_cmd(ref))
    assert r.returncode == 0, r.stderr[-4000:]
    reference = load_file(str(tmp_path / "ref" / "run" / "model.safetensors"))

    cfg = write_config(tmp_path / "cut" / "cfg.yaml", dataset, **common)
    out = tmp_path / "cut" / "run"
    cmd = train_cmd(cfg)
    proc = subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    deadline = time.time() + 300
    while not (out / "metrics.jsonl").is_file() or not (out / "metrics.jsonl").read_text().strip():
        assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        assert time.time() < deadline
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGTERM)  # the trainer and its loader worker
    _, err = proc.communicate(timeout=300)
    err = err.decode()
    assert proc.returncode == 143, err[-3000:]
    lines = [line for line in err.splitlines() if line.startswith("train:")]
    assert len(lines) == 1 and "SIGTERM received: stopped after step" in lines[0], err[-3000:]
    stopped_at = int(lines[0].split("stopped after step ")[1].split()[0])
    assert 1 <= stopped_at < STEPS
    ckpt = out / "checkpoints" / f"step-{stopped_at:08d}"
    assert (ckpt / "COMPLETE").is_file() and not (out / "model.safetensors").exists()
    assert json.loads((ckpt / "trainer_state.json").read_text())["step"] == stopped_at

    r = run(cmd)
    assert r.returncode == 0, r.stderr[-4000:]
    resumed = load_file(str(out / "model.safetensors"))
    assert resumed.keys() == reference.keys()
    for k in reference:
        assert torch.equal(resumed[k], reference[k]), k
    assert [m["step"] for m in metrics(out)] == list(range(1, STEPS + 1))
