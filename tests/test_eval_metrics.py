"""Trajectory and reconstruction metrics against independent computations: ATE is 0 for a GT
moved by any similarity, ATE/RPE equal evo's command-line tools on the written TUM files, and
accuracy/completion equal a brute-force nearest-neighbour computation."""
import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slamformer.core.geometry import sim3_matrix
from slamformer.metrics import (accuracy_completion, apply_sim3_to_poses, ate, reconstruction, rpe,
                                static_camera_ate, transform)
from slamformer.slam.outputs import write_tum


def random_trajectory(n, rng, step=0.1):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.1, size=(n, 3)), 0)).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(scale=step, size=(n, 3)), 0)
    return T


@pytest.mark.parametrize("seed", range(4))
def test_ate_zero_under_similarity(seed):
    rng = np.random.default_rng(seed)
    gt = random_trajectory(20, rng)
    S = sim3_matrix(float(rng.uniform(0.1, 10)), Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3) * 5)
    est = apply_sim3_to_poses(np.linalg.inv(S), gt)
    res = ate(gt, est)
    assert res["rmse"] < 1e-9 and res["max"] < 1e-9
    np.testing.assert_allclose(res["sim3"], S, atol=1e-8)
    r = rpe(gt, est)
    assert r["trans"]["rmse"] < 1e-9 and r["rot_deg"]["rmse"] < 1e-5
    # without scale a scaled copy is not aligned
    if abs(np.cbrt(np.linalg.det(S[:3, :3])) - 1) > 0.05:
        assert ate(gt, est, with_scale=False)["rmse"] > 1e-3


@pytest.mark.parametrize("seed", [0, 1])
def test_static_camera_ate_is_the_best_aligned_single_point(seed):
    """A camera that never moves has one position; any similarity maps it to one point c, whose
    error is the RMS distance of the GT positions from c. Brute force over candidate points
    (around the centroid, and the GT positions themselves) finds no c better than ours, and a
    noisy but moving estimate, aligned by `ate`, beats it."""
    rng = np.random.default_rng(seed)
    gt = random_trajectory(25, rng)
    static = static_camera_ate(gt)["rmse"]
    p = gt[:, :3, 3]
    cands = np.vstack([p.mean(0) + rng.normal(scale=0.05, size=(2000, 3)), p, p.mean(0)])
    errors = np.sqrt(np.mean(np.sum((p[None] - cands[:, None]) ** 2, axis=2), axis=1))
    assert static == pytest.approx(errors.min(), rel=1e-12) and (errors >= static - 1e-12).all()
    noisy = gt @ random_trajectory(25, rng, step=0.01)
    assert ate(gt, noisy)["rmse"] < static


def evo_number(tool, gt, est, *args):
    """The RMSE evo's command-line tool saves (full precision, from its results zip)."""
    exe = Path(sys.executable).parent / tool
    if not exe.exists() and shutil.which(tool) is None:
        pytest.skip(f"{tool} (pip package evo, dev extra) not installed")
    results = Path(est).with_name(f"{tool}_{len(args)}.zip")
    cmd = [str(exe if exe.exists() else tool), "tum", str(gt), str(est), "-as", *args, "--no_warnings",
           "--save_results", str(results)]
    subprocess.run(cmd, capture_output=True, text=True, check=True)
    with zipfile.ZipFile(results) as z:
        return float(json.loads(z.read("stats.json"))["rmse"])


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_ate_and_rpe_equal_evo(tmp_path, seed):
    rng = np.random.default_rng(seed)
    n = 30
    gt = random_trajectory(n, rng)
    noise = random_trajectory(n, rng, step=0.01)
    est = apply_sim3_to_poses(sim3_matrix(2.5, Rotation.random(random_state=seed).as_matrix(), [1, 2, 3]), gt @ noise)
    stamps = 100.0 + np.arange(n) * 0.1
    write_tum(tmp_path / "gt.txt", stamps, gt)
    write_tum(tmp_path / "est.txt", stamps, est)
    ours = ate(gt, est)["rmse"]
    assert ours > 1e-3
    assert ours == pytest.approx(evo_number("evo_ape", tmp_path / "gt.txt", tmp_path / "est.txt"), rel=1e-5)
    ours_rpe = rpe(gt, est)
    evo_t = evo_number("evo_rpe", tmp_path / "gt.txt", tmp_path / "est.txt", "--delta", "1", "--delta_unit", "f")
    assert ours_rpe["trans"]["rmse"] == pytest.approx(evo_t, rel=1e-5)
    evo_r = evo_number("evo_rpe", tmp_path / "gt.txt", tmp_path / "est.txt", "--delta", "1", "--delta_unit", "f",
                       "--pose_relation", "angle_deg")
    assert ours_rpe["rot_deg"]["rmse"] == pytest.approx(evo_r, rel=1e-5)


def test_accuracy_completion_equal_brute_force():
    rng = np.random.default_rng(3)
    pred, gt = rng.normal(size=(300, 3)), rng.normal(size=(200, 3)) + 0.1
    d = np.linalg.norm(pred[:, None] - gt[None], axis=-1)
    got = accuracy_completion(pred, gt, threshold=0.3)
    assert got["accuracy"] == pytest.approx(d.min(1).mean(), rel=1e-12)
    assert got["completion"] == pytest.approx(d.min(0).mean(), rel=1e-12)
    assert got["chamfer"] == pytest.approx((d.min(1).mean() + d.min(0).mean()) / 2, rel=1e-12)
    assert got["completion_ratio"] == pytest.approx((d.min(0) < 0.3).mean())


def test_reconstruction_recipe_recovers_a_rigidly_offset_cloud():
    """A prediction that is the GT surface up to a small rigid offset (what the trajectory
    Sim(3) leaves) scores ~0 after ICP, and clearly worse without ICP."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(-1, 1, (4000, 2))
    gt = np.c_[xy, 0.3 * np.sin(3 * xy[:, 0]) + 0.2 * np.cos(2 * xy[:, 1])]
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("xyz", [2, -3, 1.5], degrees=True).as_matrix()
    offset[:3, 3] = [0.03, -0.02, 0.02]
    pred = transform(offset, gt)
    with_icp = reconstruction(pred, gt, num_points=0)
    without = reconstruction(pred, gt, num_points=0, icp=False)
    assert with_icp["chamfer"] < 1e-6 < 0.01 < without["chamfer"]
    np.testing.assert_allclose(with_icp["icp"], np.linalg.inv(offset), atol=1e-6)
    # sampling: a fixed number of points each side, reproducible by seed
    a = reconstruction(pred, gt, num_points=500, seed=1, icp=False)
    b = reconstruction(pred, gt, num_points=500, seed=1, icp=False)
    c = reconstruction(pred, gt, num_points=500, seed=2, icp=False)
    assert a["chamfer"] == b["chamfer"] != c["chamfer"]
