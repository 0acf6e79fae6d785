"""Issue 21's bar: the tiny model, from random weights, overfits one batch of real rendered views
(a walk through a procedural apartment, builtin simulator) with the trainer's own step, loss and
optimiser: depth AbsRel <= 0.3 x the batch's constant-depth AbsRel, rotation error <= 0.3 x the
identity poses', translation direction <= 20 deg, with `configs/train/tiny.yaml`'s model and
from-scratch loss settings (main's tiny model and published loss stayed at the constant-depth
floor on such a batch).

Four views of 56x42 (4 x 3 patches): the bar still tells the settings apart at that size (after
300 steps: 0.28 x constant depth; the linear patch head 0.55 x, the published loss 0.59 x), in
about 80 s of one core (six views of 84x56 took 155 s and ended at the same 0.28 x)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from datagen.scenes import procedural
from datagen.shards import Frame, shard_name, write_manifest, write_shard
from datagen.sim import open_scene
from datagen.sim.camera import centered_pinhole, look_at
from slamformer.core.config import load_config
from slamformer.model import SLAMFormer
from training.config import TrainConfig
from training.overfit import baseline_scores, first_batch, is_overfit, overfit_batch

REPO = Path(__file__).resolve().parents[1]
W, H, VIEWS = 56, 42, 4


def rendered_walk(root: Path, seed: int = 3, n: int = VIEWS) -> Path:
    """A one-sequence dataset: n views rendered along a shortest path through a procedural
    apartment, 0.25 m apart, looking ahead with a slow turn, from 1.4 m."""
    scene = procedural.generate(seed, root / "scene", preset="apartment", texture_size=64)
    sim = open_scene(scene, backend="builtin", agent_radius=0.18)
    rng = np.random.default_rng(seed)
    path = np.zeros((0, 3))
    while len(path) < 2 or np.linalg.norm(np.diff(path, axis=0), axis=1).sum() < 0.25 * n + 1.0:
        a, b = sim.sample_navigable(2, rng, main_island=True)
        path = sim.shortest_path(a, b)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    K = centered_pinhole(W, H, 90.0)
    frames = []
    for i in range(n):
        s = 0.25 * i
        eye = np.array([np.interp(s, arc, path[:, k]) for k in range(3)]) + [0.0, 1.4, 0.0]
        ahead = np.array([np.interp(s + 1.0, arc, path[:, k]) for k in range(3)]) + [0.0, 1.4, 0.0]
        d = ahead - eye
        yaw = np.radians(4.0 * i)                      # a slow turn: rotations of a few degrees
        d = np.array([np.cos(yaw) * d[0] - np.sin(yaw) * d[2], -0.1 * np.linalg.norm(d), np.sin(yaw) * d[0] + np.cos(yaw) * d[2]])
        cam2world = look_at(eye, eye + d)
        rgb, depth = sim.render(K, W, H, cam2world)
        frames.append(Frame(rgb, depth, K, cam2world, timestamp=0.1 * i))
    sim.close()
    name = shard_name("train", 0)
    write_shard(root / "ds" / "shards" / name, [("walk_000", frames)], rgb_format="png", depth_format="npy")
    write_manifest(root / "ds", {"seed": seed, "sequences": [{"id": "walk_000", "shard": name, "num_frames": n}],
                                 "source": {"backend": "builtin", "metric": True}})
    return root / "ds"


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    ds = rendered_walk(tmp_path_factory.mktemp("overfit"))
    cfg = load_config(TrainConfig, str(REPO / "configs/train/tiny.yaml"),
                      [f"data.sources.0.paths=[{ds}]", "data.sources.0.exclude_sequences=[]",
                       f"data.sources.0.num_views={VIEWS}", "data.sources.0.max_interval=1",
                       f"data.buckets.resolutions=[[{W},{H}]]", "data.buckets.weights=[1.0]"])
    b = first_batch(cfg)
    assert b["images"].shape == (1, VIEWS, 3, H, W) and b["valid"].float().mean() > 0.9
    return b, cfg


def run(batch, cfg, loss_cfg, steps):
    """The config's model (tiny, the V1.1 conv point head) from its random init."""
    torch.manual_seed(0)  # torch's thread count is the session's (one per `make test` worker)
    model = SLAMFormer(cfg.model.size, conv_point_head=cfg.model.conv_point_head, init_std=cfg.model.init_std).train()
    return overfit_batch(model, batch, loss_cfg, steps=steps, lr=cfg.optim.lr, min_lr=cfg.optim.min_lr, warmup_steps=10)


@pytest.mark.slow
def test_tiny_model_overfits_one_rendered_batch_with_the_from_scratch_loss(batch):
    b, cfg = batch
    base = baseline_scores(b)
    assert base.abs_rel > 0.1 and base.rot_err_deg > 1.0     # a batch with something to learn
    history = run(b, cfg, cfg.loss, steps=300)
    final = history[-1][2]
    assert final.abs_rel <= 0.3 * base.abs_rel, (final, base)
    assert final.rot_err_deg <= 0.3 * base.rot_err_deg, (final, base)
    assert final.trans_dir_err_deg <= 20.0, (final, base)
    assert is_overfit(final, base)
