"""The pieces of one training iteration: the three chained modes (nothing detached), the
published weight-decay groups and LR schedule, and the trainer config checks."""
import math

import pytest
import torch

from _model_helpers import IMAGE_SIZE, active_tiny, images
from slamformer.model import full_mode_input
from training.step import ThreeModeStep, learning_rate, param_groups


def test_three_mode_step_is_the_published_chain():
    model = active_tiny()
    x = images(5)  # odd N: the split is N // 2 = 2
    with torch.no_grad():
        got = ThreeModeStep(model)(x)
        o1 = model(x, mode="causal")
        o2 = model(x, mode="mixed", map_tokens=o1["map_tokens"])
        o3 = model(mode="full", map_tokens=torch.cat([o1["map_tokens"][:, :2], o2["map_tokens"][:, 2:]], 1),
                   image_size=IMAGE_SIZE)
    for mode, ref in (("causal", o1), ("mixed", o2), ("full", o3)):
        for k in ("local_points", "conf", "camera_poses", "map_tokens"):
            torch.testing.assert_close(got[mode][k], ref[k], atol=0, rtol=0)


def test_nothing_is_detached_between_the_modes():
    """The full-mode outputs depend on the images only through the causal and mixed passes'
    map tokens: a gradient reaching the images (and the register token, used only when image
    tokens are embedded) shows nothing was detached."""
    model = active_tiny().train()
    x = images(4).requires_grad_(True)
    out = ThreeModeStep(model)(x)
    out["full"]["local_points"].sum().backward()
    assert x.grad is not None and x.grad[:, :2].abs().sum() > 0 and x.grad[:, 2:].abs().sum() > 0
    assert model.register_token.grad.abs().sum() > 0
    # and the full-mode loss reaches the mixed pass for the second half only
    model.zero_grad()
    x2 = images(4)
    o1 = model(x2, mode="causal")
    t1 = o1["map_tokens"].detach().requires_grad_(True)
    o2 = model(x2, mode="mixed", map_tokens=t1)
    t2 = o2["map_tokens"]
    t2.retain_grad()
    o3 = model(mode="full", map_tokens=full_mode_input(t1, t2), image_size=IMAGE_SIZE)
    o3["points"].sum().backward()
    assert t2.grad[:, :2].abs().sum() == 0 and t2.grad[:, 2:].abs().sum() > 0


def test_weight_decay_groups_follow_the_published_rule():
    model = active_tiny()
    model.freeze(encoder=True, register_token=True)
    groups = param_groups(model, 0.05)
    names = {id(p): n for n, p in model.named_parameters()}
    decay = {names[id(p)] for p in groups[0]["params"]}
    no_decay = {names[id(p)] for p in groups[1]["params"]}
    assert groups[0]["weight_decay"] == 0.05 and groups[1]["weight_decay"] == 0.0
    assert "decoder.0.attn.qkv.weight" in decay and "camera_head.fc_rot.weight" in decay
    assert "decoder.0.attn.qkv.bias" in no_decay and "decoder.0.norm1.weight" in no_decay
    assert "decoder.0.ls1.gamma" in no_decay
    assert not any(n.startswith("encoder.") or n == "register_token" for n in decay | no_decay)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert decay | no_decay == trainable and not decay & no_decay


def test_learning_rate_is_the_published_warmup_and_cosine():
    peak, low = 1e-5, 1e-8
    assert learning_rate(0.0, peak, low, 0.5, 10) == 0.0
    assert learning_rate(0.25, peak, low, 0.5, 10) == pytest.approx(0.5 * peak)
    assert learning_rate(0.5, peak, low, 0.5, 10) == pytest.approx(peak)
    e = 3.7
    assert learning_rate(e, peak, low, 0.5, 10) == pytest.approx(
        low + (peak - low) * 0.5 * (1 + math.cos(math.pi * (e - 0.5) / 9.5)))
    assert learning_rate(10.0, peak, low, 0.5, 10) == pytest.approx(low)
    assert learning_rate(12.0, peak, low, 0.5, 10) == pytest.approx(low)  # past the end: the floor


def test_shipped_train_configs_load_and_check():
    from slamformer.core.config import ConfigError, load_config
    from training.config import TrainConfig, check_train_config

    tiny = load_config(TrainConfig, "configs/train/tiny.yaml")
    check_train_config(tiny)
    assert tiny.model.size == "tiny" and tiny.val.sources and tiny.data.sources[0].exclude_sequences == ["*_001"]
    for name in ("paper", "hm3d_long", "finetune"):
        with pytest.raises(ConfigError, match="init"):  # a published checkpoint is required
            check_train_config(load_config(TrainConfig, f"configs/train/{name}.yaml"))
        cfg = load_config(TrainConfig, f"configs/train/{name}.yaml", ["init=/w/model.safetensors", "data_root=/mnt/d"])
        check_train_config(cfg)
        assert all(p.startswith("/mnt/d/") for s in cfg.data.sources for p in s.paths)
    paper = load_config(TrainConfig, "configs/train/paper.yaml", ["init=/w.pth"])
    counts = {s.name: s.samples_per_epoch for s in paper.data.sources}
    assert counts == {"arkitscenes": 4500, "scannetpp": 2250, "scannet": 4500, "hypersim": 1200, "blendedmvs": 2250,
                      "megadepth": 2250, "mvs_synth": 450, "hm3d": 1500}
    assert paper.mixed_precision == "bf16" and paper.optim.lr == 1e-5 and paper.optim.betas == [0.9, 0.95]
    assert paper.data.buckets.weights == [2, 2, 2, 1, 1, 1] and {s.num_views for s in paper.data.sources} == {12}
    long = load_config(TrainConfig, "configs/train/hm3d_long.yaml", ["init=/w.pth"])
    assert long.data.sources[0].num_views == 32 and long.data.buckets.resolutions[0][0] == 224
    with pytest.raises(ConfigError, match="model.size"):
        check_train_config(load_config(TrainConfig, "configs/train/tiny.yaml", ["model.size=auto"]))


def test_the_mixed_loss_reaches_the_causal_pass():
    """Frames [0, N//2) enter the mixed pass only as the causal pass's map tokens: a gradient of
    the mixed outputs reaching those frames' images shows nothing was detached before the
    mixed pass (backpropagating the full mode alone cannot see such a detach)."""
    model = active_tiny().train()
    x = images(4).requires_grad_(True)
    out = ThreeModeStep(model)(x)
    out["mixed"]["local_points"][:, 2:].sum().backward()
    assert x.grad[:, :2].abs().sum() > 0
