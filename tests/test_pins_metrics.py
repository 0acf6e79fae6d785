"""Metric values pinned against independent computations (issue 26, item 1: "metric values").

- Validation's depth metrics (`training.validation.depth_metrics`): a hand-worked case whose
  numbers are in the comments: the per-view scale is median(gt / pred) over valid pixels only,
  AbsRel divides by the GT, delta1 is strict (< 1.25), and each view has its own scale.
- Validation's pose metrics (`pose_metrics`): a hand-worked two-view case, a brute-force numpy /
  scipy loop over ordered pairs with the relative pose inv(T_i) T_j (camera j in camera i's
  frame), and the gauge freedom the model's frame has (any similarity of the world changes
  nothing).
- The evaluation (`training.evaluate.evaluate_sequence`) with the runner replaced by a scripted
  one whose keyframes are *detected* (a non-prefix subset of the frames): the TUM files carry
  the keyframes' own json timestamps and GT poses, the ATE is that of those frames, and the
  accuracy (estimate -> GT) and completion (GT -> estimate) equal brute-force nearest-neighbour
  distances against the keyframes' back-projected GT depth.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from training.validation import depth_metrics, pose_metrics


# ---------------------------------------------------------------- validation: depth
def test_depth_metrics_hand_worked():
    """Two views of 2 x 3 pixels, 5 valid each (odd: torch's median is then the plain one).

    View 0: gt   = 1 2 4 | 5 10 (0: invalid)     pred = 1 1 2 | 3 4 (50)
            gt/pred over valid = 1 2 2 1.667 2.5 -> median s = 2 (the invalid pixel's
            ratio 0 would move the median to 1.667); s * pred = 2 2 4 6 8
            AbsRel = (1/1 + 0 + 0 + 1/5 + 2/10) / 5 = 0.28
            max(p/g, g/p) = 2 1 1 1.2 1.25 -> delta1 = 3/5 (1.25 itself is not < 1.25)
    View 1: gt   = 3 3 3 | 3 3 (7: invalid)      pred = 1 1 1 | 1 1.5 (1)
            gt/pred = 3 3 3 3 2 -> s = 3 (one scale for both views would be the median of
            all ten ratios, 2); s * pred = 3 3 3 3 4.5
            AbsRel = (1.5/3) / 5 = 0.1; ratios 1 1 1 1 1.5 -> delta1 = 4/5
    View 2: no valid pixel -> NaN (left out of the means)."""
    gt = torch.tensor([[[1.0, 2.0, 4.0], [5.0, 10.0, 0.0]],
                       [[3.0, 3.0, 3.0], [3.0, 3.0, 7.0]],
                       [[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]])[None]
    pred = torch.tensor([[[1.0, 1.0, 2.0], [3.0, 4.0, 50.0]],
                         [[1.0, 1.0, 1.0], [1.0, 1.5, 1.0]],
                         [[2.0, 2.0, 2.0], [2.0, 2.0, 2.0]]])[None]
    valid = torch.tensor([[[True, True, True], [True, True, False]],
                          [[True, True, True], [True, True, False]],
                          [[False] * 3, [False] * 3]])[None]
    m = depth_metrics(pred, gt, valid)
    assert m["abs_rel"].shape == (1, 3)
    np.testing.assert_allclose(m["abs_rel"][0, :2].numpy(), [0.28, 0.1], rtol=1e-6)
    np.testing.assert_allclose(m["delta1"][0, :2].numpy(), [0.6, 0.8], rtol=1e-6)
    assert torch.isnan(m["abs_rel"][0, 2]) and torch.isnan(m["delta1"][0, 2])


def test_depth_metrics_are_scale_free_per_view():
    """A prediction that is the GT times a different factor per view is perfect: AbsRel 0,
    delta1 1 (the fit undoes any per-view scale, not one shared by the batch)."""
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(2, 3, 5, 7, generator=g) * 4 + 0.5
    factors = torch.tensor([[0.1, 3.0, 17.0], [0.5, 1.0, 250.0]])[..., None, None]
    valid = torch.rand(2, 3, 5, 7, generator=g) > 0.3
    m = depth_metrics(gt * factors, gt, valid)
    np.testing.assert_allclose(m["abs_rel"].numpy(), 0.0, atol=1e-6)
    np.testing.assert_allclose(m["delta1"].numpy(), 1.0)


# ---------------------------------------------------------------- validation: poses
def _pose(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _pose_metrics_numpy(pred, gt):
    """Ordered pairs i != j, relative pose inv(T_i) @ T_j of each, scipy's rotation angle of
    inv(rel_pred) rel_gt and the angle between the two translations; both means, degrees."""
    rot, trans = [], []
    n = len(gt)
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            rp, rg = np.linalg.inv(pred[i]) @ pred[j], np.linalg.inv(gt[i]) @ gt[j]
            rot.append(np.degrees(Rotation.from_matrix(rp[:3, :3].T @ rg[:3, :3]).magnitude()))
            a, b = rp[:3, 3], rg[:3, 3]
            trans.append(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))
    return np.mean(rot), np.mean(trans)


def test_pose_metrics_hand_worked_two_views():
    """GT: camera 0 at the origin, camera 1 one metre along +x, no rotation. Prediction:
    camera 1 at (0, 1, 0) turned 30 deg about z.
    Pair (0, 1): relative rotation 30 deg off; directions (0, 1, 0) vs (1, 0, 0): 90 deg.
    Pair (1, 0): in camera 1's frame camera 0 is at -R^T (0, 1, 0) = (-0.5, -0.866, 0) vs the
    GT's (-1, 0, 0): cos 0.5, 60 deg. Means: rotation 30, direction (90 + 60) / 2 = 75."""
    R30 = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    gt = np.stack([np.eye(4), _pose(np.eye(3), [1, 0, 0])])
    pred = np.stack([np.eye(4), _pose(R30, [0, 1, 0])])
    m = pose_metrics(torch.from_numpy(pred)[None], torch.from_numpy(gt)[None])
    assert float(m["rot_err_deg"][0]) == pytest.approx(30.0, abs=1e-6)
    assert float(m["trans_dir_err_deg"][0]) == pytest.approx(75.0, abs=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pose_metrics_equal_a_brute_force_loop_and_ignore_the_gauge(seed):
    """Random poses (full 3-D rotations) of 5 views, 2 sequences: the numbers equal the numpy
    loop; and a prediction that is the GT moved by a similarity of the world (the frame and
    scale the model is free to choose) scores 0 and 0, while the same motion applied in the
    camera frames (right-multiplied) does not."""
    rng = np.random.default_rng(seed)
    B, N = 2, 5

    def poses():
        return np.stack([[_pose(Rotation.random(random_state=rng.integers(1 << 30)).as_matrix(), rng.normal(size=3))
                          for _ in range(N)] for _ in range(B)])

    gt, pred = poses(), poses()
    m = pose_metrics(torch.from_numpy(pred), torch.from_numpy(gt))
    for b in range(B):
        rot, trans = _pose_metrics_numpy(pred[b], gt[b])
        assert float(m["rot_err_deg"][b]) == pytest.approx(rot, abs=1e-6)
        assert float(m["trans_dir_err_deg"][b]) == pytest.approx(trans, abs=1e-6)
    S = _pose(2.7 * Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3) * 3)
    moved = S @ gt
    moved[..., :3, :3] /= 2.7  # rotation R_S R_i, position S(t_i): the same cameras in another frame
    m = pose_metrics(torch.from_numpy(moved), torch.from_numpy(gt))
    np.testing.assert_allclose(m["rot_err_deg"].numpy(), 0.0, atol=1e-4)
    np.testing.assert_allclose(m["trans_dir_err_deg"].numpy(), 0.0, atol=1e-4)
    wrong = gt @ _pose(Rotation.random(random_state=seed + 7).as_matrix(), [0.0, 0.0, 0.0])
    assert float(pose_metrics(torch.from_numpy(wrong), torch.from_numpy(gt))["rot_err_deg"].min()) > 1.0


# ---------------------------------------------------------------- evaluation, scripted runner
N_FRAMES = 8
DETECTED = [0, 2, 3, 6]  # what the scripted keyframe test accepts: not a prefix of the frames
STAMPS = 100.0 + np.cumsum([0.0, 0.125, 0.5, 0.25, 0.75, 0.375, 1.0, 0.0625])  # irregular, not 0.1 * index
H, W = 12, 16


class ScriptedSLAM:
    """Stands in for `slamformer.slam.SLAM` with its interface: the keyframe test accepts the
    frames in `DETECTED` (mode "detect") or every frame (mode "all"); the estimate is the GT
    of the keyframes moved by the similarity `S_INV` (so the ATE's alignment recovers S), and
    the predicted points are the first keyframe's GT points plus `EXTRA` points, moved the same
    way. Per-frame poses (output.per_frame_poses) likewise."""

    plan: dict = {}

    def __init__(self, model, cfg, viewer=None):
        self.cfg, self.num_frames, self.keyframes, self.stamps = cfg, 0, [], {}

    def add_frame(self, rgb, timestamp=None, name=None):
        from slamformer.slam.runner import FrameInfo
        index = self.num_frames
        self.num_frames += 1
        self.stamps[index] = float(index if timestamp is None else timestamp)
        is_kf = self.cfg.keyframe.mode == "all" or index in DETECTED
        if is_kf:
            self.keyframes.append(index)
        return FrameInfo(index, self.stamps[index], is_kf, len(self.keyframes))

    def finish(self):
        from slamformer.slam.runner import SLAMResult
        p = self.plan
        kf = np.array(self.keyframes)
        est = np.stack([p["S_inv"] @ p["gt"][i] for i in kf])
        est[:, :3, :3] /= np.cbrt(np.linalg.det(p["S_inv"][:3, :3]))
        pts = np.full((len(kf), H, W, 3), np.nan, np.float32)  # NaN: not a point (dropped)
        first = p["points_net"]
        pts.reshape(-1, 3)[: len(first)] = first
        frames = None
        if self.cfg.output.per_frame_poses:
            allp = np.stack([p["S_inv"] @ p["gt"][i] for i in range(self.num_frames)])
            allp[:, :3, :3] /= np.cbrt(np.linalg.det(p["S_inv"][:3, :3]))
            frames = {"indices": np.arange(self.num_frames), "timestamps": np.array([self.stamps[i] for i in
                                                                                      range(self.num_frames)]),
                      "cam2world": allp}
        return SLAMResult(frame_indices=kf, timestamps=np.array([self.stamps[i] for i in kf]), cam2world=est,
                          points=pts, local_points=pts, conf=np.ones((len(kf), H, W), np.float32),
                          colors=np.zeros((len(kf), H, W, 3), np.uint8), K=np.tile(np.eye(3), (len(kf), 1, 1)),
                          image_size=(H, W), input_size=(H, W), frames=frames, frontend=None,
                          stats={"frames": self.num_frames, "backend_passes": 1, "fps": 1.0, "stage_fps": {}})


def _backproject(depth, K, T):
    """World points of the valid pixels (pixel centres at integer coordinates), by hand."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    return cam @ T[:3, :3].T + T[:3, 3]


# the module-scoped SLAM run is made once, on one worker
pytestmark = pytest.mark.xdist_group("pins_metrics")


@pytest.fixture(scope="module")
def scripted_run(tmp_path_factory):
    from data_fixtures import PLANE_D, PLANE_N, make_frames
    from datagen.shards import write_manifest, write_shard
    from slamformer.core.geometry import sim3_matrix
    import slamformer.slam as slam_pkg
    from training.evaluate import EvalConfig, evaluate_sequences

    root = tmp_path_factory.mktemp("pins_eval")
    rng = np.random.default_rng(5)
    frames = make_frames(N_FRAMES, rng, H=H, W=W)
    for f, t in zip(frames, STAMPS):
        f.timestamp = float(t)
    write_shard(root / "ds" / "shards" / "train-000000.tar", [("s", frames)], depth_format="npy")
    write_manifest(root / "ds", {"sequences": [{"id": "s", "shard": "train-000000.tar", "num_frames": N_FRAMES}]})
    gt = np.stack([f.cam2world for f in frames])
    gt_pts = {i: _backproject(frames[i].depth_m, frames[i].K, frames[i].cam2world) for i in range(N_FRAMES)}
    assert np.abs(gt_pts[0] @ PLANE_N - PLANE_D).max() < 1e-5  # the hand back-projection is right
    # the estimate's points: keyframe 0's GT points, 1 cm noise, plus 20 stray points 0.3-0.5 m
    # off the plane: accuracy (estimate -> GT) and completion (GT -> estimate) differ a lot
    stray = gt_pts[0][:20] + PLANE_N * rng.uniform(0.3, 0.5, (20, 1))
    pred_gt_frame = np.concatenate([gt_pts[0] + rng.normal(scale=0.01, size=gt_pts[0].shape), stray])
    S = sim3_matrix(2.0, Rotation.from_euler("xyz", [10, -20, 35], degrees=True).as_matrix(), [0.5, -1.0, 2.0])
    S_inv = np.linalg.inv(S)
    points_net = pred_gt_frame @ S_inv[:3, :3].T + S_inv[:3, 3]
    ScriptedSLAM.plan = {"gt": gt, "S_inv": S_inv, "points_net": points_net.astype(np.float32)}
    cfg = EvalConfig(keyframes="detect", frontend_only=True, per_frame=True, num_points=0, gt_points_per_keyframe=0,
                     icp=False)
    cfg.slam.output.conf_percentile = 0.0
    mp = pytest.MonkeyPatch()
    mp.setattr(slam_pkg, "SLAM", ScriptedSLAM)
    try:
        res = evaluate_sequences(None, root / "ds", None, cfg, root / "out")
    finally:
        mp.undo()
    # what the evaluation should find, computed here: the GT of the detected keyframes only
    gt_kf = np.concatenate([gt_pts[i] for i in DETECTED])
    pred_aligned = points_net.astype(np.float32).astype(np.float64) @ S[:3, :3].T + S[:3, 3]
    d = np.linalg.norm(pred_aligned[:, None] - gt_kf[None], axis=-1)
    return {"row": res["sequences"]["s"], "out": root / "out" / "s", "gt": gt, "accuracy": d.min(1).mean(),
            "completion": d.min(0).mean(), "ratio": (d.min(0) < 0.05).mean()}


def test_evaluation_with_detected_keyframes_writes_their_own_timestamps_and_poses(scripted_run):
    """The keyframes the runner detected are frames 0, 2, 3, 6: the TUM files hold exactly
    those frames' json timestamps (not the first four, not the keyframe or frame indices) and
    their GT poses; the frontend-only run's file likewise; the per-frame file holds every frame."""
    from slamformer import metrics
    from slamformer.slam.outputs import read_tum

    row, out, gt = scripted_run["row"], scripted_run["out"], scripted_run["gt"]
    assert row["keyframes"] == len(DETECTED) and row["frames"] == N_FRAMES
    ts_gt, poses_gt = read_tum(out / "groundtruth.txt")
    ts_est, poses_est = read_tum(out / "trajectory.txt")
    np.testing.assert_allclose(ts_gt, STAMPS[DETECTED], atol=1e-6)
    np.testing.assert_allclose(ts_est, STAMPS[DETECTED], atol=1e-6)
    np.testing.assert_allclose(poses_gt, gt[DETECTED], atol=1e-6)
    ts_fe, _ = read_tum(out / "trajectory_frontend.txt")
    np.testing.assert_allclose(ts_fe, STAMPS[DETECTED], atol=1e-6)
    ts_all, _ = read_tum(out / "trajectory_all_frames.txt")
    np.testing.assert_allclose(ts_all, STAMPS, atol=1e-6)
    # the estimate is the GT up to a similarity: ATE ~0 and scale 1 / 2 (the estimate is S^-1 of the GT)
    assert row["ate_rmse_m"] < 1e-6 and row["ate_scale"] == pytest.approx(2.0, rel=1e-6)
    assert row["frontend_ate_rmse_m"] < 1e-6 and row["ate_all_frames_rmse_m"] < 1e-6
    # the static-camera floor is that of the detected keyframes' GT positions
    p = gt[DETECTED, :3, 3]
    static = np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, axis=1)))
    assert row["static_ate_rmse_m"] == pytest.approx(static, rel=1e-9)
    assert metrics.static_camera_ate(gt[:len(DETECTED)])["rmse"] != pytest.approx(static, rel=1e-3)  # a prefix differs


def test_evaluation_accuracy_and_completion_equal_brute_force(scripted_run):
    """accuracy_m: mean distance from each (Sim(3)-aligned) estimated point to its nearest GT
    point; completion_m: from each GT point (the detected keyframes' depth, back-projected with
    their GT poses) to its nearest estimate; chamfer their mean; completion ratio under 5 cm."""
    row, want = scripted_run["row"], scripted_run
    assert want["completion"] > 4 * want["accuracy"] > 0.1  # the case tells the two apart
    assert row["accuracy_m"] == pytest.approx(want["accuracy"], rel=1e-5)
    assert row["completion_m"] == pytest.approx(want["completion"], rel=1e-5)
    assert row["chamfer_m"] == pytest.approx((want["accuracy"] + want["completion"]) / 2, rel=1e-5)
    assert row["completion_ratio"] == pytest.approx(want["ratio"], abs=1e-9)


def test_reconstruction_accuracy_is_prediction_to_gt():
    """`metrics.reconstruction` (the recipe evaluate calls), without ICP or sampling: a
    prediction covering a third of a GT square plus far outliers has a large accuracy (its
    outliers) and a completion from the uncovered GT; both by brute force, through `sim3`."""
    from slamformer.core.geometry import sim3_matrix
    from slamformer.metrics import reconstruction

    rng = np.random.default_rng(2)
    gt = np.c_[rng.uniform(0, 3, (600, 2)), np.zeros(600)]
    pred = np.concatenate([gt[gt[:, 0] < 1] + rng.normal(scale=0.005, size=(int((gt[:, 0] < 1).sum()), 3)),
                           rng.uniform(-2, 5, (100, 3)) + [0, 0, 3]])
    S = sim3_matrix(0.5, Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix(), [1.0, 2.0, -0.5])
    pred_net = pred @ np.linalg.inv(S)[:3, :3].T + np.linalg.inv(S)[:3, 3]
    got = reconstruction(pred_net, gt, S, num_points=0, icp=False)
    d = np.linalg.norm(pred[:, None] - gt[None], axis=-1)
    assert got["accuracy"] == pytest.approx(d.min(1).mean(), rel=1e-9)
    assert got["completion"] == pytest.approx(d.min(0).mean(), rel=1e-9)
    assert got["completion_ratio"] == pytest.approx((d.min(0) < 0.05).mean())
    assert got["accuracy"] > 2 * got["completion"] > 0.2


def test_runner_detected_keyframes_keep_their_frame_index_and_timestamp(monkeypatch):
    """The real runner (tiny model) with its keyframe test scripted to accept frames 2, 3 and 6
    of 8 (frame 0 always is one): `frame_indices` are the input-frame indices 0, 2, 3, 6 (what
    evaluate indexes its GT with) and `timestamps` the timestamps those frames were given, not
    the keyframe ordinals; the per-frame trajectory keeps every frame's own timestamp."""
    import dataclasses

    from _model_helpers import IMAGE_SIZE, active_tiny
    from slamformer.slam import SLAM, SLAMConfig, keyframes

    real, calls = keyframes.decide, []

    def scripted(P0, P1, tau, rotation_deg=0.0):
        calls.append(len(calls) + 1)  # the frame index of the frame being tested (frame 0 is not)
        return dataclasses.replace(real(P0, P1, tau, rotation_deg), is_keyframe=calls[-1] in DETECTED)

    monkeypatch.setattr(keyframes, "decide", scripted)
    cfg = SLAMConfig(image_width=IMAGE_SIZE[1])
    cfg.output.per_frame_poses = True
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # passes this small run ~100x slower with 2 threads on a busy 2-core machine
    try:
        slam = SLAM(active_tiny(seed=3), cfg)
        rng = np.random.default_rng(0)
        infos = [slam.add_frame(rng.integers(0, 256, (*IMAGE_SIZE, 3), dtype=np.uint8), float(t)) for t in STAMPS]
        res = slam.finish()
    finally:
        torch.set_num_threads(threads)
    assert [i.index for i in infos] == list(range(N_FRAMES)) and calls == list(range(1, N_FRAMES))
    assert [i.index for i in infos if i.is_keyframe] == DETECTED
    assert res.frame_indices.tolist() == DETECTED
    np.testing.assert_array_equal(res.timestamps, STAMPS[DETECTED])
    assert res.cam2world.shape == (len(DETECTED), 4, 4)
    assert res.frames["indices"].tolist() == list(range(N_FRAMES))
    np.testing.assert_array_equal(res.frames["timestamps"], STAMPS)
