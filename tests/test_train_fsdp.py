"""FSDP2 through accelerate on two gloo CPU processes (`configs/accelerate/fsdp_cpu_2proc.yaml`):
the first step equals DDP's, checkpoints are written in per-process parts (nothing gathered),
kill -9 and a rerun end bit-identical to an uninterrupted run, the final weights are whole and
load by path, and a DDP checkpoint folder and an FSDP one each refuse the other strategy."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from test_train import ENV, REPO, dataset, metrics, run, write_config  # noqa: F401 (dataset: the fixture)
from train_fixtures import free_port

# 2-process runs of the trainer; the module's runs are made once, on one worker
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("train_fsdp")]

FSDP_CONFIG = REPO / "configs" / "accelerate" / "fsdp_cpu_2proc.yaml"
STEPS = 4


def launch(config: Path, *overrides: str, fsdp: bool = True) -> list[str]:
    strategy = ["--config_file", str(FSDP_CONFIG)] if fsdp else ["--multi_gpu", "--num_processes", "2"]
    return [sys.executable, "-m", "accelerate.commands.launch", *strategy,
            "--main_process_port", str(free_port()), "-m", "training.train",
            "--config", str(config), "--quiet", *overrides]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, dataset):
    """One uninterrupted FSDP run (with validation, SLAM validation on the gathered model and the
    first step's gradients saved) and the first step of the same run under DDP."""
    root = tmp_path_factory.mktemp("fsdp_runs")
    out = {}
    for name, fsdp in (("fsdp", True), ("ddp", False)):
        cfg = (write_config(root / name / "cfg.yaml", dataset, max_steps=STEPS, save_every=2) if fsdp else
               write_config(root / name / "cfg.yaml", dataset, validation=False, max_steps=1))  # its first step
        r = run(launch(cfg, "fault.save_first_step_grads=true", *(["val.slam_sequences=1"] if fsdp else []),
                       fsdp=fsdp), timeout=900)
        assert r.returncode == 0, r.stderr[-4000:]
        out[name] = root / name
    return out


def test_first_step_equals_ddp_and_the_final_model_is_whole(runs):
    fsdp, ddp = (metrics(runs[k] / "run") for k in ("fsdp", "ddp"))
    # The same draws and the same initial weights: the first loss (before any update) is the same
    # forward pass, gathered from the parts instead of replicated: equal to float32 rounding.
    assert fsdp[0]["loss/total"] == pytest.approx(ddp[0]["loss/total"], rel=1e-6)
    g_fsdp = load_file(str(runs["fsdp"] / "run" / "first_step_grads.safetensors"))
    g_ddp = load_file(str(runs["ddp"] / "run" / "first_step_grads.safetensors"))
    assert g_fsdp.keys() == g_ddp.keys() and len(g_ddp) > 50
    for k in g_ddp:  # reduce-scatter vs all-reduce of the same two gradients: 1e-5 of each norm
        assert (g_fsdp[k] - g_ddp[k]).norm() <= 1e-5 * g_ddp[k].norm() + 1e-12, k

    from slamformer.checkpoint import load_pretrained

    final = runs["fsdp"] / "run" / "model.safetensors"
    model, report = load_pretrained(final)
    assert report.missing == [] and report.unexpected == []
    whole = load_file(str(final))
    assert whole.keys() == load_file(str(runs["ddp"] / "run" / "model.safetensors")).keys()
    summary = json.loads((runs["fsdp"] / "run" / "summary.json").read_text())
    assert summary["steps"] == STEPS and summary["processes"] == 2
    # SLAM validation ran on the main process with the gathered model (no collective hang).
    assert "val/slam/ate_rmse_m" in metrics(runs["fsdp"] / "run", "val")[-1]


def test_checkpoints_are_parts_written_by_each_process(runs):
    ckpt = runs["fsdp"] / "run" / "checkpoints" / f"step-{STEPS:08d}"
    marker = json.loads((ckpt / "COMPLETE").read_text())
    assert marker["strategy"] == "fsdp" and marker["processes"] == 2
    names = set(marker["files"])
    for rank in (0, 1):
        assert {f"model-{rank}.safetensors", f"optimizer-{rank}.safetensors", f"optimizer-{rank}.json",
                f"rng-{rank}.safetensors"} <= names
    assert not {"model.safetensors", "optimizer.safetensors"} & names  # nothing whole on one process
    # The two parts of every parameter, end to end along dim 0, are the final weights (the last
    # checkpoint is the last step): halves of one model, not two copies of it.
    parts = [load_file(str(ckpt / f"model-{r}.safetensors")) for r in (0, 1)]
    whole = load_file(str(runs["fsdp"] / "run" / "model.safetensors"))
    assert parts[0].keys() == parts[1].keys() == {f"model.{k}" for k in whole}
    from slamformer.checkpoint import load_pretrained

    buffers = {n for n, _ in load_pretrained(runs["fsdp"] / "run" / "model.safetensors")[0].named_buffers()}
    sharded = 0
    for k, v in whole.items():
        a, b = parts[0][f"model.{k}"], parts[1][f"model.{k}"]
        if k in buffers:  # not sharded: both processes hold it whole
            assert torch.equal(a, v) and torch.equal(b, v), k
        else:  # rows split over the processes (a tensor of one row: all of it on process 0)
            assert torch.equal(torch.cat([a, b]), v), k
            assert a.shape[0] == -(-v.shape[0] // 2), k
            sharded += 1
    assert sharded > 50 and buffers
    # Each process's AdamW moments are its parameters' parts: about half of the model each.
    numel = sum(v.numel() for v in whole.values())
    for r in (0, 1):
        opt = load_file(str(ckpt / f"optimizer-{r}.safetensors"))
        moments = sum(v.numel() for k, v in opt.items() if k.endswith(".exp_avg"))
        assert 0.4 * numel < moments < 0.6 * numel, (r, moments, numel)


def test_kill_9_then_rerun_gives_the_uninterrupted_weights(tmp_path, runs, dataset):
    cfg = write_config(tmp_path / "cfg.yaml", dataset, max_steps=STEPS, save_every=2)
    out = tmp_path / "run"
    cmd = launch(cfg, "fault.save_first_step_grads=true", "val.slam_sequences=1")
    proc = subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    deadline = time.time() + 600
    while not (out / "checkpoints" / "step-00000002" / "COMPLETE").is_file():
        assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        assert time.time() < deadline
        time.sleep(0.05)
    time.sleep(0.5)  # in steps 3-4 or writing checkpoint 4
    os.killpg(proc.pid, signal.SIGKILL)  # the launcher and both processes, as a node going down
    proc.wait()
    assert not (out / "model.safetensors").exists()
    r = run(cmd, timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    reference = load_file(str(runs["fsdp"] / "run" / "model.safetensors"))
    resumed = load_file(str(out / "model.safetensors"))
    assert resumed.keys() == reference.keys()
    for k in reference:
        assert torch.equal(resumed[k], reference[k]), k
    assert [m["step"] for m in metrics(out)] == list(range(1, STEPS + 1))


@pytest.mark.parametrize("folder,fsdp,said", [
    ("fsdp", False, "written by an FSDP run over 2 processes"),
    ("ddp", True, "written by a DDP run"),
])
def test_each_strategy_refuses_the_others_checkpoints(tmp_path, runs, folder, fsdp, said):
    cfg = runs[folder] / "cfg.yaml"
    r = run(launch(cfg, "max_steps=6", "--allow-config-change", fsdp=fsdp), timeout=600)
    assert r.returncode != 0
    lines = [line for line in r.stderr.splitlines() if line.startswith("train (process 0):")]
    assert len(lines) == 1 and said in lines[0] and "Resume it with" in lines[0], r.stderr[-3000:]
    assert ("fsdp_cpu_2proc.yaml" if folder == "fsdp" else "cpu_2proc.yaml") in lines[0]
    assert str(REPO / "training") not in r.stderr  # no traceback of ours


def test_lora_under_fsdp_shards_the_adapters_and_ends_merged(tmp_path, dataset):
    """LoRA (`model.lora`) under FSDP: each process's checkpoint part holds its rows of the
    adapters and nothing of the frozen base; the final model is the base with B A folded in,
    computed here from the two parts put end to end."""
    from slamformer.checkpoint import save_model
    from slamformer.model import SLAMFormer

    torch.manual_seed(7)
    init = tmp_path / "init.safetensors"
    save_model(SLAMFormer("tiny"), init)
    cfg = write_config(tmp_path / "cfg.yaml", dataset, validation=False, max_steps=2, save_every=2, init=str(init),
                       model={"size": "auto", "lora": {"rank": 4, "alpha": 8.0}},
                       optim={"lr": 1e-2, "min_lr": 1e-4, "warmup_epochs": 0.0})
    r = run(launch(cfg), timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    ckpt = tmp_path / "run" / "checkpoints" / "step-00000002"
    parts = [load_file(str(ckpt / f"model-{rank}.safetensors")) for rank in (0, 1)]
    assert parts[0].keys() == parts[1].keys() and len(parts[0]) == 56  # 28 adapted layers, A and B each
    assert all(k.endswith((".lora_a", ".lora_b")) for k in parts[0])
    adapters = {k.removeprefix("model."): torch.cat([parts[0][k], parts[1][k]]) for k in parts[0]}
    base = load_file(str(init))
    final = load_file(str(tmp_path / "run" / "model.safetensors"))
    assert final.keys() == base.keys()
    adapted = 0
    for k, w in base.items():
        prefix = k[: -len("weight")]
        if not (k.endswith(".weight") and prefix + "lora_a" in adapters):
            assert torch.equal(final[k], w), k  # frozen and not adapted: the base, bit for bit
            continue
        a, b = adapters[prefix + "lora_a"], adapters[prefix + "lora_b"]
        assert a.shape == (4, w.shape[1]) and b.shape == (w.shape[0], 4) and b.abs().max() > 0, k
        assert torch.allclose(final[k], w + (8.0 / 4) * (b @ a), rtol=1e-5, atol=1e-7), k
        adapted += 1
    assert adapted == 28
