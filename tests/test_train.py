"""The trainer end to end on CPU (tiny model, small generated shards): the run folder, exact
resume after kill -9, two gloo processes against one with twice the batch, the collective skip
of non-finite steps, and the refusal of a changed config. Runs are subprocesses: the CLI a
user types (`python -m training.train`, `accelerate launch -m training.train`)."""
from __future__ import annotations

import json
import math
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

# the trainer's test helpers (also imported from here by other test files)
from train_fixtures import (ENV, REPO, TINY_RUN_STEPS, metrics, run, tiny_run_config, train_cmd,  # noqa: F401
                            weights, write_config)

pytestmark = pytest.mark.slow  # every test runs the trainer's CLI


@pytest.fixture(scope="module")
def dataset(train_dataset):
    """conftest's `train_dataset` (built once per session): six 10-frame sequences, *_001 held out."""
    return train_dataset


@pytest.fixture(scope="module")
def overfit_dataset(train_overfit_dataset):
    """conftest's `train_overfit_dataset`: two sequences of exactly 4 frames (with 4 views, no zoom
    and no jitter every sample of a sequence is the same, so a tiny model can memorise them)."""
    return train_overfit_dataset


def overfit_data(dataset) -> dict:
    """The overfit dataset's samples as they are: all 4 views, no zoom, no colour jitter."""
    return {"sources": [{"name": "syn", "paths": [str(dataset)], "samples_per_epoch": 2, "num_views": 4,
                         "max_interval": 1}],
            "buckets": {"resolutions": [[56, 42]], "weights": [1.0], "zoom_px": 0}, "jitter": {"prob": 0.0}}


@pytest.fixture(scope="module")
def batch2_first_step_grads(build_once, overfit_dataset):
    """The first step's gradients (taken before clipping: the learning rate plays no part) of
    one process with batch 2 on the overfit data: what two processes of batch 1, and batch 1
    accumulated twice, must give. One run for both tests."""
    def build(folder):
        cfg = write_config(folder / "cfg.yaml", overfit_dataset, validation=False, max_steps=1,
                           data=overfit_data(overfit_dataset))
        r = run(train_cmd(cfg, "fault.save_first_step_grads=true", "batch_size=2", "save_every=100"))
        assert r.returncode == 0, r.stderr[-3000:]

    return weights(build_once("batch2_first_step_grads", build) / "run" / "first_step_grads.safetensors")


def test_a_run_writes_its_folder_and_its_weights_load_by_path(tmp_path, dataset):
    cfg = write_config(tmp_path / "cfg.yaml", dataset, logging={"log_every": 1, "tensorboard": True}, eval_every=3)
    r = run(train_cmd(cfg, "val.slam_sequences=1"))
    assert r.returncode == 0, r.stderr[-4000:]
    out = tmp_path / "run"
    for name in ("config.yaml", "metrics.jsonl", "model.safetensors", "loss_curve.png", "summary.json"):
        assert (out / name).is_file(), name
    assert list((out / "tensorboard").rglob("events.out.tfevents.*")), "no TensorBoard event file"
    train = metrics(out)
    assert [r["step"] for r in train] == [1, 2, 3, 4, 5, 6]
    # the LR of every step: the published schedule at that step's fractional epoch (4 steps an
    # epoch of 4 samples, 6 steps = 1.5 epochs, no warmup), computed here, not by the trainer
    for r in train:
        progress = ((r["step"] - 1) / 4) / 1.5
        assert r["lr"] == pytest.approx(1e-5 + (2e-3 - 1e-5) * 0.5 * (1 + math.cos(math.pi * progress)), rel=1e-12)
    need = {"lr", "loss/total", "loss/causal/loss", "loss/mixed/camera", "loss/full/pointmap", "grad_norm",
            "samples_per_s", "frames_per_s", "peak_memory_mb", "data_wait_share", "epoch"}
    assert need <= set(train[0])
    val = metrics(out, "val")
    assert [r["step"] for r in val] == [3, 6]
    assert {"val/total", "val/full/abs_rel", "val/full/delta1", "val/causal/rot_err_deg",
            "val/mixed/trans_dir_err_deg"} <= set(val[0])
    assert val[0]["val/sequences"] == 2
    # the SLAM evaluation of a held-out sequence (ATE after Sim(3), reconstruction) beside the losses
    assert val[0]["val/slam/ate_rmse_m"] >= 0 and val[0]["val/slam/chamfer_m"] > 0
    # Checkpoints every 2 steps, the newest `keep_last` (2) kept, each marked complete.
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == ["step-00000004", "step-00000006"]
    assert all((out / "checkpoints" / c / "COMPLETE").is_file() for c in ckpts)

    from slamformer.checkpoint import load_pretrained
    model, report = load_pretrained(out / "model.safetensors")
    assert model.config.dim == 64 and report.size == "tiny"
    # the final weights are those of the last checkpoint's model
    ckpt = weights(out / "checkpoints" / "step-00000006" / "model.safetensors")
    final = weights(out / "model.safetensors")
    assert all(torch.equal(final[k], ckpt["model." + k]) for k in final)
    # The rerun of a finished run does nothing (and says so).
    again = run(train_cmd(cfg, "val.slam_sequences=1", quiet=False))  # the message is logged
    assert again.returncode == 0, again.stderr[-2000:]
    assert "already complete" in again.stderr
    assert weights(out / "model.safetensors").keys() == final.keys()


def test_kill_9_then_resume_gives_the_uninterrupted_weights(tmp_path, dataset, tiny_train_run):
    """A run killed (SIGKILL) past its step-3 checkpoint and rerun ends bit-identical to an
    uninterrupted run without validation (conftest's `tiny_train_run`: 8 steps, checkpoints
    every 2). Checkpoints every 3 steps of 4-step epochs: the resume is mid-epoch (at 3 or 6),
    where the loader's position matters (at an epoch boundary a wrong position would not show)."""
    steps = TINY_RUN_STEPS
    reference = weights(tiny_train_run / "model.safetensors")

    # The interrupted run also validates every 3 steps: validation must not change training either.
    cfg = write_config(tmp_path / "cut" / "cfg.yaml", dataset, max_steps=steps, eval_every=3, save_every=3)
    out = tmp_path / "cut" / "run"
    cmd = train_cmd(cfg)
    proc = subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while not (out / "checkpoints" / "step-00000003" / "COMPLETE").is_file():
        assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        assert time.time() < deadline
        time.sleep(0.05)
    time.sleep(0.3)  # somewhere in steps 4-6, possibly while writing checkpoint 6
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "model.safetensors").exists()
    newest = max(p for p in (out / "checkpoints").glob("step-*") if (p / "COMPLETE").is_file())
    assert json.loads((newest / "trainer_state.json").read_text())["micro_batches_in_epoch"] in (2, 3)  # mid-epoch
    # Leftovers that must never be taken for a checkpoint: a folder being written, one without its marker.
    (out / "checkpoints" / ".tmp-step-00000007").mkdir(exist_ok=True)
    (out / "checkpoints" / "step-00000099").mkdir()
    r = run(cmd)
    assert r.returncode == 0, r.stderr[-4000:]
    resumed = weights(out / "model.safetensors")
    assert resumed.keys() == reference.keys()
    for k in reference:
        assert torch.equal(resumed[k], reference[k]), k
    assert [m["step"] for m in metrics(out)] == list(range(1, steps + 1))  # no step logged twice
    assert not (out / "checkpoints" / ".tmp-step-00000007").exists()


def test_resume_with_a_changed_config_names_the_keys(tmp_path, dataset, tiny_train_run):
    """A copy of a finished run (conftest's `tiny_train_run`), rerun with its config."""
    shutil.copytree(tiny_train_run, tmp_path / "run")
    cfg = tiny_run_config(tmp_path / "cfg.yaml", dataset)
    more = f"max_steps={TINY_RUN_STEPS + 2}"
    r = run(train_cmd(cfg, "optim.lr=0.01", more))
    assert r.returncode == 2
    assert "optim.lr" in r.stderr and "max_steps" in r.stderr and "Traceback" not in r.stderr
    r = run(train_cmd(cfg, more, "--allow-config-change"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert [m["step"] for m in metrics(tmp_path / "run")] == list(range(1, TINY_RUN_STEPS + 3))


def test_non_finite_steps_are_skipped_then_stop_the_run(tmp_path, dataset):
    cfg = write_config(tmp_path / "cfg.yaml", dataset, validation=False, max_steps=4)
    r = run(train_cmd(cfg, "fault.nan_loss_steps=[1]"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "non-finite loss on sequences" in r.stderr and "_000" in r.stderr
    last = metrics(tmp_path / "run")[-1]
    assert last["skipped_steps"] == 1
    cfg = write_config(tmp_path / "b" / "cfg.yaml", dataset, validation=False, max_steps=6, max_consecutive_skips=2)
    r = run(train_cmd(cfg, "fault.nan_loss_steps=[2,3]"))
    assert r.returncode == 1
    assert "2 consecutive steps" in r.stderr and "Traceback" not in r.stderr


def test_two_processes_equal_one_with_twice_the_batch_and_overfit(tmp_path, overfit_dataset, batch2_first_step_grads):
    """accelerate launch --multi_gpu --num_processes 2 (gloo on CPU): the first step's averaged
    gradients equal a 1-process run with batch 2 on the same draws; the loss falls by half;
    a NaN on rank 0 alone makes both ranks skip (no hang)."""
    steps = 16  # the loss halves within 4 steps; the last three logged (steps 11-16) stay below half
    common = ["fault.save_first_step_grads=true", "optim.lr=3e-3", "optim.min_lr=1e-4", "save_every=100"]
    two = run(train_cmd(write_config(tmp_path / "two" / "cfg.yaml", overfit_dataset, validation=False, max_steps=steps,
                                     data=overfit_data(overfit_dataset)), *common, "fault.nan_loss_steps=[8]",
                        "logging.log_every=2", processes=2), timeout=900)
    assert two.returncode == 0, two.stderr[-4000:]
    g1 = batch2_first_step_grads
    g2 = weights(tmp_path / "two" / "run" / "first_step_grads.safetensors")
    assert g1.keys() == g2.keys() and len(g1) > 50
    # float32 sums in another order: each tensor within 1e-3 of its own norm, plus a floor of
    # 1e-6 of the whole gradient's norm for tiny, cancellation-dominated ones (a bias or two)
    total = torch.sqrt(sum((g ** 2).sum() for g in g1.values()))
    for k in g1:
        assert (g2[k] - g1[k]).norm() <= 1e-3 * g1[k].norm() + 1e-6 * total, k
    summary = json.loads((tmp_path / "two" / "run" / "summary.json").read_text())
    assert summary["processes"] == 2 and summary["skipped_steps"] == 1 and summary["samples_seen"] == 2 * steps
    losses = [m["loss/total"] for m in metrics(tmp_path / "two" / "run") if "loss/total" in m]
    assert max(losses[-3:]) <= 0.5 * losses[0], losses


def test_cli_errors_are_one_line_with_exit_2(tmp_path, dataset):
    r = run([sys.executable, "-m", "training.train", "--config", str(tmp_path / "nope.yaml")])
    assert r.returncode == 2 and "config file not found" in r.stderr and "Traceback" not in r.stderr
    cfg = write_config(tmp_path / "cfg.yaml", dataset)
    r = run(train_cmd(cfg, "optim.lrr=1"))
    assert r.returncode == 2 and "optim.lrr" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "afile").write_text("x")
    r = run(train_cmd(cfg, f"out={tmp_path / 'afile'}"))
    assert r.returncode == 2 and "not a folder" in r.stderr
    r = run(train_cmd(cfg, "model.size=huge"))
    assert r.returncode == 2 and "model.size" in r.stderr
    # data-config mistakes are config errors too (they exited 1)
    r = run(train_cmd(cfg, "data.buckets.weights=[1.0,2.0]"))
    assert r.returncode == 2 and "1 resolutions but 2 weights" in r.stderr and "Traceback" not in r.stderr
    r = run(train_cmd(cfg, "data.sources.0.paths=[]"))
    assert r.returncode == 2 and "set paths" in r.stderr, r.stderr[-2000:]
    # under accelerate launch the config error is said once, by process 0 (the launcher adds its
    # own ChildFailedError report and exits 1: it does not pass the child's code on)
    r = run(train_cmd(cfg, "data.buckets.weights=[1.0,2.0]", processes=2))
    assert r.returncode != 0
    assert r.stderr.count("1 resolutions but 2 weights") == 1 and "train (process 0):" in r.stderr, r.stderr[-3000:]


def test_accumulation_bf16_and_checkpointing(tmp_path, overfit_dataset, batch2_first_step_grads):
    """optim.grad_accum=2 x batch 1 (accelerator.accumulate) gives the first-step gradients of
    batch 2; bf16 autocast with gradient checkpointing trains with finite losses."""
    data = overfit_data(overfit_dataset)
    cfg = write_config(tmp_path / "accum2" / "cfg.yaml", overfit_dataset, validation=False, max_steps=1, data=data)
    r = run(train_cmd(cfg, "fault.save_first_step_grads=true", "optim.grad_accum=2"))
    assert r.returncode == 0, r.stderr[-3000:]
    accum2 = weights(tmp_path / "accum2" / "run" / "first_step_grads.safetensors")
    total = torch.sqrt(sum((g ** 2).sum() for g in batch2_first_step_grads.values()))
    for k, g in batch2_first_step_grads.items():
        assert (accum2[k] - g).norm() <= 1e-3 * g.norm() + 1e-6 * total, k
    cfg = write_config(tmp_path / "bf16" / "cfg.yaml", overfit_dataset, validation=False, max_steps=3, data=data)
    r = run(train_cmd(cfg, "mixed_precision=bf16", "model.grad_checkpointing=true", quiet=False))  # its log says so
    assert r.returncode == 0, r.stderr[-3000:]
    assert "mixed precision bf16" in r.stderr
    losses = [m["loss/total"] for m in metrics(tmp_path / "bf16" / "run")]
    assert len(losses) == 3 and all(math.isfinite(x) for x in losses)
