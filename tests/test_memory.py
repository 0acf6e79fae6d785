"""The memory planner (`training.memory`) against what a real CPU step holds: weights, gradients
and AdamW state byte for byte, and the tensors a three-mode step keeps for backward (counted on
the real step with `saved_tensors_hooks`, real CPU attention kernels) within 25 %, with and
without gradient checkpointing; the CLI's JSON line and its --gpu-gb search."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from slamformer.core.config import ConfigError, load_config
from slamformer.model import SLAMFormer
from training.config import TrainConfig
from training.losses import three_mode_loss
from training.memory import MB, count_step_activations, estimate, most_views, step_batch

pytestmark = pytest.mark.slow  # real and meta-device three-mode steps, the CLI
from training.step import ThreeModeStep, param_groups

REPO = Path(__file__).resolve().parents[1]
W, H, N = 56, 42, 4


def tiny_cfg(*overrides):
    return load_config(TrainConfig, REPO / "configs" / "train" / "tiny.yaml", list(overrides))


def real_model(cfg):
    torch.manual_seed(0)
    m = cfg.model
    model = SLAMFormer(m.size, conv_point_head=m.conv_point_head, attn_impl="blocks").train()
    model.freeze(encoder=m.freeze_encoder, register_token=m.freeze_register_token, camera=m.freeze_camera_head)
    if m.grad_checkpointing:
        model.set_grad_checkpointing(decoder=True, heads=True)
    return model


@pytest.mark.parametrize("checkpointing,precision", [(False, "no"), (True, "no"), (False, "bf16"), (True, "bf16")])
def test_activations_within_25_percent_of_a_real_step(checkpointing, precision):
    cfg = tiny_cfg(f"model.grad_checkpointing={str(checkpointing).lower()}", f"mixed_precision={precision}")
    model = real_model(cfg)
    batch = step_batch(1, N, W, H, "cpu", torch.float32)
    # the real step: real tensors, the CPU's own attention kernels (fused_attention=False), and
    # under bf16 CPU autocast (the trainer's accelerate autocast on a GPU)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        real = count_step_activations(model, batch, cfg.loss, fused_attention=False).total_bytes
    est = estimate(cfg, views=N, resolution=(W, H))
    assert abs(est.activations_mb * MB - real) <= 0.25 * real, (est.activations_mb, real / MB)
    if precision == "bf16":  # the float32 count: an upper bound under autocast
        assert est.activations_mb * MB >= real


def test_checkpointing_keeps_less_and_the_count_is_not_trivially_small():
    """A count that missed the decoder (or counted nothing) would pass a loose tolerance: pin
    that checkpointing saves most of it and that the count exceeds the decoder's own inputs."""
    plain = estimate(tiny_cfg(), views=N, resolution=(W, H)).activations_mb
    ckpt = estimate(tiny_cfg("model.grad_checkpointing=true"), views=N, resolution=(W, H)).activations_mb
    assert ckpt < 0.6 * plain
    # lower bound by hand: every decoder block of the three passes keeps at least its input
    # (N frames x tokens x width, float32) under checkpointing
    cfg = tiny_cfg()
    model = real_model(cfg)
    tokens = (W // 14) * (H // 14) + model.config.num_register_tokens
    per_block_input = N * tokens * model.config.dim * 4
    assert ckpt * MB >= 3 * len(model.decoder) * per_block_input


def test_weights_grads_and_adamw_state_are_exact():
    cfg = tiny_cfg("model.freeze_encoder=true")
    model = real_model(cfg)
    est = estimate(cfg, views=N, resolution=(W, H))
    opt = torch.optim.AdamW(param_groups(model, 0.05), lr=1e-4)
    batch = step_batch(1, N, W, H, "cpu", torch.float32)
    outputs = ThreeModeStep(model)(batch["images"])
    outputs = {m: {k: v.float() for k, v in o.items() if k != "map_tokens"} for m, o in outputs.items()}
    total, _ = three_mode_loss(outputs, batch, cfg.loss)
    total.backward()
    opt.step()
    nbytes = lambda ts: sum(t.numel() * t.element_size() for t in ts)  # noqa: E731
    assert est.weights_mb * MB == nbytes(model.parameters())
    assert est.grads_mb * MB == nbytes(p.grad for p in model.parameters() if p.grad is not None)
    state = [v for s in opt.state.values() for v in s.values() if isinstance(v, torch.Tensor)]
    assert est.optimizer_mb * MB == nbytes(state)
    assert est.trainable < est.parameters  # the frozen encoder is not in the optimizer


def test_fsdp_divides_the_states_and_ddp_adds_its_buckets():
    cfg = tiny_cfg()
    one = estimate(cfg, views=N, resolution=(W, H))
    ddp = estimate(cfg, views=N, resolution=(W, H), processes=4, strategy="ddp")
    fsdp = estimate(cfg, views=N, resolution=(W, H), processes=4, strategy="fsdp")
    assert ddp.grads_mb == 2 * one.grads_mb and ddp.optimizer_mb == one.optimizer_mb
    assert fsdp.optimizer_mb == pytest.approx(one.optimizer_mb / 4) and fsdp.grads_mb == pytest.approx(one.grads_mb / 4)
    assert one.weights_mb / 4 < fsdp.weights_mb < one.weights_mb  # a shard plus two gathered blocks
    assert fsdp.activations_mb == one.activations_mb


def test_most_views_is_the_largest_that_fits(monkeypatch):
    """The search gives a scan's answer with few estimates (each a meta-device step: minutes for
    `large`): on growing peak curves of three shapes, for budgets between every two view counts
    up to 128, then once on the real estimates."""
    import types

    import training.memory as memory

    cfg = tiny_cfg()
    real = {n: estimate(cfg, n, (W, H)).peak_mb for n in (6, 7)}
    assert real[6] < real[7]
    calls = []
    curves = {"linear": lambda n: 500.0 + 90.0 * n,   # what the estimates are like
              "convex": lambda n: 500.0 + 2.0 * n * n,
              "cubic": lambda n: 500.0 + 0.01 * n ** 3,
              "concave": lambda n: 500.0 + 900.0 * n ** 0.5}
    for name, curve in curves.items():
        monkeypatch.setattr(memory, "estimate", lambda c, n, *a: calls.append(n) or types.SimpleNamespace(peak_mb=curve(n)))
        most = 0
        for views in range(2, 128):
            calls.clear()
            budget_mb = (curve(views) + curve(views + 1)) / 2
            assert most_views(cfg, (W, H), budget_mb / 1024, 1, "ddp") == views, (name, views)
            assert len(set(calls)) == len(calls), (name, views, calls)
            most = max(most, len(calls))
        assert most <= (4 if name == "linear" else 11), (name, most)  # bisection: 9
        assert most_views(cfg, (W, H), curve(128) / 1024, 1, "ddp") == 128
        assert most_views(cfg, (W, H), curve(2) / 2 / 1024, 1, "ddp") == 0
    monkeypatch.undo()
    assert most_views(cfg, (W, H), (real[6] + real[7]) / 2 / 1024, 1, "ddp", limit=8) == 6


def test_cli_prints_the_figures_and_json_last():
    r = subprocess.run([sys.executable, "-m", "training.memory", "--config", "configs/train/tiny.yaml",
                        "data.buckets.resolutions=[[56,42]]", "data.buckets.weights=[1.0]", "--json"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    result = json.loads(lines[-1])
    for key in ("weights_mb", "grads_mb", "optimizer_mb", "activations_mb", "peak_mb"):
        assert result[key] > 0 and any(line.strip().startswith(key) for line in lines[:-1]), key
    assert result["resolution"] == [56, 42] and result["views"] == 8
    r = subprocess.run([sys.executable, "-m", "training.memory", "--config", "configs/train/tiny.yaml", "optim.lrr=1"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "optim.lrr" in r.stderr and "Traceback" not in r.stderr


def test_the_accelerate_config_gives_the_total_processes_and_the_strategy(tmp_path):
    from training.memory import processes_from_accelerate

    repo = Path(__file__).resolve().parents[1] / "configs" / "accelerate"
    assert processes_from_accelerate(str(repo / "fsdp_8gpu_bf16.yaml")) == (8, "fsdp")
    assert processes_from_accelerate(str(repo / "8gpu_bf16.yaml")) == (8, "ddp")
    multi = tmp_path / "multi.yaml"  # accelerate's num_processes is the total over the machines
    multi.write_text("distributed_type: FSDP\nnum_machines: 4\nnum_processes: 32\n")
    assert processes_from_accelerate(str(multi)) == (32, "fsdp")
    bad = tmp_path / "bad.yaml"
    bad.write_text("num_processes: eight\n")
    with pytest.raises(ConfigError, match="num_processes must be a whole number"):
        processes_from_accelerate(str(bad))
