"""SLAM evaluation metrics, as the field computes them (numpy + scipy; no torch).

- `ate`: absolute trajectory error of camera positions after a Sim(3) Umeyama alignment of the
  estimate onto the ground truth (`evo_ape tum GT EST -as`: translation part, RMSE etc.).
- `rpe`: relative pose error between consecutive poses (`evo_rpe tum GT EST -as --delta 1
  --delta_unit f`), translation (metres) and rotation (degrees), after the same alignment.
- `reconstruction`: the NICER-SLAM recipe (code/evaluation/eval_rec.py): the predicted points
  are moved by the trajectory's Sim(3), refined by point-to-point ICP (threshold 0.1 m) against
  the ground truth, then `num_points` points are sampled from each side and nearest-neighbour
  distances (scipy cKDTree) give accuracy (prediction -> GT), completion (GT -> prediction),
  chamfer (their mean) and the completion ratio under 5 cm. ICP is `small_gicp`'s
  point-to-point ICP (a small C++ library; open3d is the reference's choice but huge).
- `associate`: timestamp matching as evo's `matching_time_indices` (nearest, |dt| <= max_diff).
Units are the ground truth's (metres). Imports numpy, scipy (and small_gicp lazily).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from slamformer.core.geometry import rotation_angle_deg, sim3_matrix, umeyama_sim3


def associate(stamps_ref: np.ndarray, stamps_est: np.ndarray, max_diff: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i_ref, i_est): for each reference stamp its nearest estimate within max_diff."""
    stamps_est = np.asarray(stamps_est, dtype=np.float64)
    iref, iest = [], []
    for i, t in enumerate(np.asarray(stamps_ref, dtype=np.float64)):
        j = int(np.argmin(np.abs(stamps_est - t)))
        if abs(stamps_est[j] - t) <= max_diff:
            iref.append(i)
            iest.append(j)
    return np.array(iref, dtype=int), np.array(iest, dtype=int)


def align_sim3(est_cam2world: np.ndarray, gt_cam2world: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """4x4 similarity S (x -> s R x + t) with gt positions ~= S(est positions)."""
    s, R, t = umeyama_sim3(est_cam2world[:, :3, 3], gt_cam2world[:, :3, 3], with_scale=with_scale)
    return sim3_matrix(s, R, t)


def apply_sim3_to_poses(S: np.ndarray, cam2world: np.ndarray) -> np.ndarray:
    """Poses moved by a similarity: rotation R_S R_i, position S(t_i) (evo's scale + transform)."""
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    R = S[:3, :3] / s
    out = np.array(cam2world, dtype=np.float64, copy=True)
    out[:, :3, :3] = R @ out[:, :3, :3]
    out[:, :3, 3] = out[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    return out


def _stats(errors: np.ndarray) -> dict:
    return {"rmse": float(np.sqrt(np.mean(errors ** 2))), "mean": float(np.mean(errors)),
            "median": float(np.median(errors)), "std": float(np.std(errors)),
            "min": float(np.min(errors)), "max": float(np.max(errors))}


def ate(gt_cam2world: np.ndarray, est_cam2world: np.ndarray, with_scale: bool = True) -> dict:
    """ATE of corresponding poses (n >= 3, positions not collinear): stats of the per-pose
    position error after alignment, plus the alignment's `scale` and matrix `sim3`."""
    gt, est = np.asarray(gt_cam2world, np.float64), np.asarray(est_cam2world, np.float64)
    if gt.shape != est.shape or gt.ndim != 3 or len(gt) < 3:
        raise ValueError(f"ATE needs >= 3 corresponding poses, got {gt.shape} and {est.shape}")
    S = align_sim3(est, gt, with_scale)
    aligned = apply_sim3_to_poses(S, est)
    out = _stats(np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1))
    out["scale"] = float(np.cbrt(np.linalg.det(S[:3, :3])))
    out["sim3"] = S
    return out


def static_camera_ate(gt_cam2world: np.ndarray) -> dict:
    """ATE of a camera that never moves (every estimated pose the same), under the Sim(3)
    alignment `ate` uses: the best similarity maps the one estimated position to any point,
    so the optimum is the GT positions' centroid and the error is each GT position's distance
    from it. The floor an estimate must beat (`ate` itself cannot align a single point)."""
    p = np.asarray(gt_cam2world, np.float64)[:, :3, 3]
    if len(p) < 1:
        raise ValueError("static-camera ATE needs >= 1 pose")
    return _stats(np.linalg.norm(p - p.mean(0), axis=1))


def rpe(gt_cam2world: np.ndarray, est_cam2world: np.ndarray, delta: int = 1, with_scale: bool = True) -> dict:
    """RPE over pairs (i, i + delta): E = inv(inv(G_i) G_j) inv(P_i) P_j with P the aligned
    estimate; `trans` stats of |t(E)|, `rot_deg` stats of angle(E)."""
    gt = np.asarray(gt_cam2world, np.float64)
    est = apply_sim3_to_poses(align_sim3(est_cam2world, gt, with_scale), est_cam2world)
    i = np.arange(len(gt) - delta)
    if len(i) == 0:
        raise ValueError(f"RPE with delta {delta} needs more than {delta} poses, got {len(gt)}")
    rel_gt = np.linalg.inv(gt[i]) @ gt[i + delta]
    rel_est = np.linalg.inv(est[i]) @ est[i + delta]
    E = np.linalg.inv(rel_gt) @ rel_est
    return {"trans": _stats(np.linalg.norm(E[:, :3, 3], axis=1)), "rot_deg": _stats(rotation_angle_deg(E[:, :3, :3]))}


def nn_distances(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Distance from each query point to its nearest reference point."""
    return cKDTree(reference).query(query, k=1, workers=-1)[0]


def accuracy_completion(pred: np.ndarray, gt: np.ndarray, threshold: float = 0.05) -> dict:
    acc = nn_distances(pred, gt)
    comp = nn_distances(gt, pred)
    return {"accuracy": float(acc.mean()), "completion": float(comp.mean()),
            "chamfer": float((acc.mean() + comp.mean()) / 2), "completion_ratio": float((comp < threshold).mean()),
            "accuracy_median": float(np.median(acc)), "completion_median": float(np.median(comp))}


def sample_points(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    if count <= 0 or len(points) <= count:
        return points
    return points[rng.choice(len(points), size=count, replace=False)]


def icp_point_to_point(source: np.ndarray, target: np.ndarray, threshold: float, max_iterations: int = 50) -> np.ndarray:
    """Rigid 4x4 T with target ~= T(source), point-to-point ICP, correspondences within threshold."""
    import small_gicp
    src = small_gicp.PointCloud(np.ascontiguousarray(source, dtype=np.float64))
    tgt = small_gicp.PointCloud(np.ascontiguousarray(target, dtype=np.float64))
    result = small_gicp.align(tgt, src, small_gicp.KdTree(tgt), registration_type="ICP",
                              max_correspondence_distance=float(threshold), max_iterations=int(max_iterations))
    return np.asarray(result.T_target_source)


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def reconstruction(pred_points: np.ndarray, gt_points: np.ndarray, sim3: np.ndarray | None = None,
                   icp_threshold: float = 0.1, num_points: int = 200_000, completion_threshold: float = 0.05,
                   seed: int = 0, icp: bool = True) -> dict:
    """NICER-SLAM-style accuracy / completion / chamfer of predicted points (network world
    frame) against GT points; `sim3` maps the prediction into the GT frame (from `ate`)."""
    rng = np.random.default_rng(seed)
    pred = np.asarray(pred_points, np.float64).reshape(-1, 3)
    gt = np.asarray(gt_points, np.float64).reshape(-1, 3)
    if len(pred) == 0 or len(gt) == 0:
        raise ValueError(f"reconstruction needs points on both sides, got {len(pred)} predicted and {len(gt)} GT")
    if sim3 is not None:
        pred = transform(sim3, pred)
    pred, gt = sample_points(pred, num_points, rng), sample_points(gt, num_points, rng)
    T = np.eye(4)
    if icp:
        T = icp_point_to_point(pred, gt, icp_threshold)
        pred = transform(T, pred)
    out = accuracy_completion(pred, gt, completion_threshold)
    out["icp"] = T
    return out
