"""Validation's baselines (`val/baseline/*`) against an independent numpy computation on the same
views: a constant depth map scaled by the per-view median fit predicts median(gt) everywhere,
so its AbsRel is mean |median(gt) / gt - 1| and its delta1 the share of pixels within 1.25 of
the median; identity poses have relative rotation error = the angle of each GT relative rotation
and an undefined translation direction (90 deg by the metric's convention)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from accelerate import Accelerator
from scipy.spatial.transform import Rotation

from data_fixtures import make_dataset
from slamformer.model import SLAMFormer
from training.config import TrainConfig
from training.data.config import SourceConfig
from training.step import ThreeModeStep
from training.validation import build_val_loader, validate


def numpy_baselines(batch) -> dict[str, float]:
    depth, valid, c2w = batch["depth"].numpy(), batch["valid"].numpy(), batch["cam2world"].numpy()
    abs_rel, delta1, rot = [], [], []
    for b in range(depth.shape[0]):
        ar, d1 = [], []
        for n in range(depth.shape[1]):
            gt = depth[b, n][valid[b, n]].astype(np.float64)
            med = np.median(gt) if len(gt) % 2 else np.sort(gt)[len(gt) // 2 - 1]  # torch's lower median
            ar.append(np.mean(np.abs(med - gt) / gt))
            d1.append(np.mean(np.maximum(med / gt, gt / med) < 1.25))
        angles = [np.degrees(Rotation.from_matrix(c2w[b, i, :3, :3].T @ c2w[b, j, :3, :3]).magnitude())
                  for i in range(c2w.shape[1]) for j in range(c2w.shape[1]) if i != j]
        abs_rel.append(np.mean(ar))
        delta1.append(np.mean(d1))
        rot.append(np.mean(angles))
    return {"abs_rel": abs_rel, "delta1": delta1, "rot_err_deg": rot}


def test_validation_reports_the_trivial_baselines_of_the_same_views(tmp_path):
    ds = make_dataset(tmp_path / "ds", {"a_000": 6, "b_000": 6}, H=48, W=64)
    cfg = TrainConfig()
    cfg.val.sources = [SourceConfig(name="v", paths=[str(ds)], samples_per_epoch=3, num_views=4, max_interval=1)]
    cfg.val.resolution = [56, 42]
    loader = build_val_loader(cfg, 0, 1)
    expected = {k: [] for k in ("abs_rel", "delta1", "rot_err_deg")}
    for batch in loader:
        for k, v in numpy_baselines(batch).items():
            expected[k] += v
    torch.manual_seed(0)
    result = validate(ThreeModeStep(SLAMFormer("tiny")), loader, cfg, Accelerator(cpu=True))
    for k, v in expected.items():
        assert result[f"val/baseline/{k}"] == pytest.approx(np.mean(v), rel=1e-5), k
    assert result["val/baseline/trans_dir_err_deg"] == pytest.approx(90.0)
    assert result["val/baseline/rot_err_deg"] > 1.0 and result["val/baseline/abs_rel"] > 0.01
