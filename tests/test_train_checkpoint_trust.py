"""Resuming trusts nothing on disk (issue 25): no file of a checkpoint is read with pickle, every
file is verified against the hash recorded when it was written, a damaged newest checkpoint is
skipped for the previous one (the result still bit-identical to an uninterrupted run, whose
`model.safetensors` is byte-identical), a run with no usable checkpoint stops with one line, and
a run whose weights stop being numbers never ends "done"."""
from __future__ import annotations

import json
import os
import pickle
import random
import shutil

import numpy as np
import pytest
import torch

from test_train import ENV, REPO, run, train_cmd, weights, write_config  # noqa: F401  (the trainer's test helpers)
from test_train import dataset  # noqa: F401  (the module-scoped fixture)
from train_fixtures import TINY_RUN_CHECKPOINTS, tiny_run_config

from training import checkpointing


class Payload:
    """Unpickling this creates `path`: the proof that a file was read with pickle."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


def plant(path, marker) -> None:
    path.write_bytes(pickle.dumps(Payload(marker)))


# ---------------------------------------------------------------- the pieces, in process
def test_optimizer_state_round_trips_through_safetensors_and_json(tmp_path):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    opt = torch.optim.AdamW([{"params": net[0].parameters(), "weight_decay": 0.0},
                             {"params": net[1].parameters(), "weight_decay": 0.05}], lr=1e-3, betas=(0.9, 0.95))
    for _ in range(3):
        net(torch.randn(5, 3)).square().sum().backward()
        opt.step()
        opt.zero_grad()
    tensors, rest = checkpointing.split_optimizer_state(opt.state_dict())
    json.dumps(rest)  # the non-tensor part is plain JSON
    again = torch.optim.AdamW(net.parameters(), lr=5.0)
    again.param_groups[:] = []
    for group in opt.param_groups:  # same group structure, other hyper-parameters
        again.add_param_group({"params": group["params"], "lr": 7.0})
    again.load_state_dict(checkpointing.join_optimizer_state(tensors, json.loads(json.dumps(rest))))
    a, b = opt.state_dict(), again.state_dict()
    assert [dict(g, betas=tuple(g["betas"])) for g in a["param_groups"]] == b["param_groups"]
    for pid in a["state"]:
        for name, value in a["state"][pid].items():
            assert torch.equal(value, b["state"][pid][name]), (pid, name)


def test_rng_state_round_trips():
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    np.random.standard_normal()  # a cached gaussian in numpy's state
    tensors, plain = checkpointing.rng_state()
    first = (torch.rand(4), np.random.rand(4), [random.random() for _ in range(4)], np.random.standard_normal())
    torch.manual_seed(9)
    np.random.seed(9)
    random.seed(9)
    checkpointing.set_rng_state(tensors, json.loads(json.dumps(plain)))
    second = (torch.rand(4), np.random.rand(4), [random.random() for _ in range(4)], np.random.standard_normal())
    assert torch.equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    assert first[2] == second[2] and first[3] == second[3]


def test_verify_names_the_damaged_file(tmp_path):
    folder = tmp_path / "step-00000001"
    folder.mkdir()
    for name in (checkpointing.MODEL_FILE, checkpointing.OPTIMIZER_TENSORS, checkpointing.OPTIMIZER_JSON,
                 checkpointing.TRAINER_STATE, *checkpointing.rng_files(0)):
        (folder / name).write_bytes(name.encode() * 10)
    checkpointing.write_marker(folder, 1, 0)
    assert checkpointing.verify(folder, 0)["step"] == 1
    data = bytearray((folder / checkpointing.OPTIMIZER_TENSORS).read_bytes())
    data[5] ^= 0xFF
    (folder / checkpointing.OPTIMIZER_TENSORS).write_bytes(bytes(data))
    with pytest.raises(checkpointing.CheckpointUnusable, match="optimizer.safetensors: its sha256 differs"):
        checkpointing.verify(folder, 0)
    with pytest.raises(checkpointing.CheckpointUnusable, match="rng-1.safetensors: not recorded"):
        checkpointing.verify(folder, 1)  # a rank whose files are not there
    (folder / checkpointing.MARKER).write_text(json.dumps({"step": 1, "epoch": 0}))  # accelerate-era marker
    (folder / "custom_checkpoint_0.pkl").write_bytes(b"x")
    with pytest.raises(checkpointing.CheckpointUnusable, match="older accelerate save_state checkpoint"):
        checkpointing.verify(folder, 0)


# ---------------------------------------------------------------- the trainer, as a user runs it
@pytest.mark.slow
def test_resume_reads_no_pickle_skips_a_damaged_checkpoint_and_stays_exact(tmp_path, dataset,  # noqa: F811
                                                                           tiny_train_run):
    """On a copy of conftest's `tiny_train_run` (8 steps, checkpoints step-4, 6 and 8 kept)."""
    ref = tiny_train_run
    oldest, previous, newest = TINY_RUN_CHECKPOINTS
    ckpts = sorted(p.name for p in (ref / "checkpoints").iterdir())
    assert ckpts == [oldest, previous, newest]
    assert not list((ref / "checkpoints").rglob("*.pkl")) and not list((ref / "checkpoints").rglob("*.bin"))

    # A copy of the run folder whose final weights were lost, with every file of the newest
    # checkpoint replaced by a pickle payload, and accelerate's pickle files planted in the
    # next one (the files `accelerator.load_state` would read).
    cut = tmp_path / "cut" / "run"
    shutil.copytree(ref, cut)
    (cut / "model.safetensors").unlink()
    (cut / "summary.json").unlink()
    marker = tmp_path / "payload-ran"
    for f in (cut / "checkpoints" / newest).iterdir():
        plant(f, marker)
    for name in ("custom_checkpoint_0.pkl", "random_states_0.pkl", "optimizer.bin", "scheduler.bin"):
        plant(cut / "checkpoints" / previous / name, marker)
    cfg = tiny_run_config(tmp_path / "cut" / "cfg.yaml", dataset)
    r = run(train_cmd(cfg, quiet=False))
    assert r.returncode == 0, r.stderr[-4000:]
    assert not marker.exists(), "a checkpoint file was unpickled"
    assert f"not resuming from {newest}" in r.stderr and "COMPLETE" in r.stderr
    assert "resuming from" in r.stderr and previous in r.stderr
    # Resumed from step 6 and retrained 7-8: the uninterrupted run's weights, bit for bit, and
    # the same bytes on disk (the safetensors header no longer comes in hash-map order).
    a, b = weights(ref / "model.safetensors"), weights(cut / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert (ref / "model.safetensors").read_bytes() == (cut / "model.safetensors").read_bytes()

    # No checkpoint verifies: one line, exit 1, nothing unpickled, no result written.
    (cut / "model.safetensors").unlink()
    for step in TINY_RUN_CHECKPOINTS:
        folder = cut / "checkpoints" / step
        target = folder / checkpointing.MODEL_FILE
        data = bytearray(target.read_bytes())
        data[len(data) // 2] ^= 0x01
        target.write_bytes(bytes(data))
    r = run(train_cmd(cfg))
    assert r.returncode == 1, r.stderr[-3000:]
    assert "Traceback" not in r.stderr and "can be resumed from" in r.stderr
    assert not (cut / "model.safetensors").exists() and not marker.exists()


@pytest.mark.slow
def test_a_run_whose_weights_stop_being_numbers_does_not_end_done(tmp_path, dataset):  # noqa: F811
    """lr 1e30: the first update blows the weights up, the second step's loss is non-finite and
    skipped, and the final validation is NaN: an error, not "done" with NaN weights."""
    cfg = write_config(tmp_path / "cfg.yaml", dataset, max_steps=2, save_every=10,
                       optim={"lr": 1e30, "min_lr": 1e30, "warmup_epochs": 0.0, "clip_grad": 0.0})
    r = run(train_cmd(cfg))
    assert r.returncode == 1, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    assert "not finite" in r.stderr or "NaN or inf" in r.stderr
    assert not (tmp_path / "run" / "model.safetensors").exists()


def test_load_pretrained_names_a_non_finite_tensor(tmp_path):
    from slamformer.checkpoint import CheckpointError, load_pretrained, save_model
    from slamformer.model import SLAMFormer

    model = SLAMFormer("tiny")
    with torch.no_grad():
        model.register_token[..., 0] = float("nan")
    save_model(model, tmp_path / "nan.safetensors")
    with pytest.raises(CheckpointError, match="NaN or inf in 1 tensor.*register_token"):
        load_pretrained(tmp_path / "nan.safetensors")


def test_a_non_finite_camera_input_gives_nan_poses_not_an_svd_error():
    """A diverged step's camera head input: NaN rotations (the trainer then skips the step)
    where `linalg.svd` raised; the finite rows of the same batch are unchanged."""
    from slamformer.heads import svd_orthogonalize

    m = torch.randn(3, 9)
    ref = svd_orthogonalize(m)
    m_bad = m.clone()
    m_bad[1, 4] = float("inf")
    out = svd_orthogonalize(m_bad)
    assert torch.isnan(out[1]).all()
    assert torch.equal(out[[0, 2]], ref[[0, 2]])


def test_a_full_disk_while_saving_is_an_os_error_naming_the_folder(tmp_path):
    """A real full file system: a 64 KiB tmpfs (mounting needs root; skipped elsewhere)."""
    from _mounts import small_tmpfs

    with small_tmpfs(tmp_path / "small", "64k") as small:
        net = torch.nn.Linear(200, 200)  # 160 KB of weights
        opt = torch.optim.AdamW(net.parameters())
        with pytest.raises(OSError, match=rf"{small / 'ckpt'}: the checkpoint could not be written.*No space left"):
            checkpointing.write_files(small / "ckpt", rank=0, main_process=True, module=net, optimizer=opt,
                                      trainer_state={})


@pytest.mark.slow
def test_a_bad_frame_in_a_loader_worker_is_one_line(tmp_path, dataset):  # noqa: F811
    """The DataLoader re-raises a worker's error with the worker's whole traceback in its
    message: the trainer prints the error's own line."""
    from test_data_check import _copy

    bad = _copy(dataset, tmp_path / "ds", shard="train-000000.tar",
                edit=lambda k, e, b: b"\xff\xd8garbage" if e == "rgb.jpg" and not k.endswith("/000000") else b)
    # (frame 0 stays good: the up-front check decodes it; the others are found by the workers)
    cfg = write_config(tmp_path / "cfg.yaml", bad, validation=False, num_workers=1)
    r = run(train_cmd(cfg))
    assert r.returncode == 1, r.stderr[-3000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert lines[0].startswith("train: ") and "rgb does not decode" in lines[0] and "train-000000.tar" in lines[0]


def test_the_checkpoints_carry_their_config_when_the_run_folders_one_is_lost(tmp_path, dataset):  # noqa: F811
    """out/config.yaml deleted (or never there: a folder copied without it): the newest
    checkpoint's own config.json still refuses a changed config, naming the key; with neither,
    resuming is refused unless asked for."""
    cfg = write_config(tmp_path / "cfg.yaml", dataset, validation=False, max_steps=2, save_every=1)
    out = tmp_path / "run"
    r = run(train_cmd(cfg))
    assert r.returncode == 0, r.stderr[-3000:]
    newest = out / "checkpoints" / "step-00000002"
    assert json.loads((newest / "config.json").read_text())["max_steps"] == 2
    assert "config.json" in json.loads((newest / "COMPLETE").read_text())["files"]  # hashed with the rest
    (out / "config.yaml").unlink()
    r = run(train_cmd(cfg, "max_steps=4"))
    assert r.returncode == 2 and "max_steps: 2 -> 4" in r.stderr, r.stderr[-3000:]
    for d in (out / "checkpoints").iterdir():  # checkpoints from before config.json was written there
        marker = json.loads((d / "COMPLETE").read_text())
        del marker["files"]["config.json"]
        (d / "config.json").unlink()
        (d / "COMPLETE").write_text(json.dumps(marker))
    (out / "config.yaml").unlink(missing_ok=True)
    r = run(train_cmd(cfg, "max_steps=4"))
    assert r.returncode == 2 and "whose run config is gone" in r.stderr, r.stderr[-3000:]
