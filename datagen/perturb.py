"""Keyframe perturbations (the paper's rotational and translational noise) with rejection, and
rendering at the accepted pose.

A perturbation is a camera-frame rotation (yaw about the camera's up axis, right-handed, so
positive turns left like the trajectory's yaw about world up; pitch about the camera x axis,
positive looks up; roll about the optical axis), applied as R' = R @ R_delta, and a world-frame translation t' = t + dt.

Two modes (PerturbConfig.mode):
- "smooth" (default): camera motion, not noise. `perturbation_track` is a smooth random process
  along the dense trajectory (each of the six channels: Gaussian-filtered white noise whose
  autocorrelation falls to 1/e over `correlation_length_m` of path, plus a small fast part of
  relative std `jitter_fraction` over `jitter_length_m`), applied to every dense pose; keyframes
  are then chosen on the perturbed poses, so consecutive keyframes are about tau apart and never
  step backwards. A rejected keyframe is re-tried with its perturbation halved, then at the
  planned pose (a small local deviation from the process instead of a pose gap).
- "independent": one independent draw per keyframe, redrawn on rejection (up to max_tries),
  then the planned pose (the behaviour before the smooth process).
A pose is rejected when the camera centre is too close to (or inside) geometry, when too little
of its render has valid depth, when it looks at something too close (median valid depth under
min_median_depth_m, or more than max_near_share of its pixels nearer than near_depth_m), or when
it is blank (grey-level std under min_grey_std). Every rejection is counted by reason; the
render of the accepted pose is kept, so each candidate is rendered at most once.
Must not import torch.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
from scipy.spatial.transform import Rotation

from .config import PerturbConfig

# Camera-frame Euler order: yaw about -y (the camera's up), then pitch about x, then roll about z
# (intrinsic). scipy's intrinsic "YXZ" about +y, so yaw enters with a minus sign.
_EULER = "YXZ"


def rotation_delta(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Camera-frame rotation (3, 3) for the given angles (see the module docstring)."""
    return Rotation.from_euler(_EULER, [-yaw_deg, pitch_deg, roll_deg], degrees=True).as_matrix()


def rotation_delta_angles(R_delta: np.ndarray) -> np.ndarray:
    """Inverse of `rotation_delta`: (yaw, pitch, roll) degrees of a camera-frame rotation."""
    a = Rotation.from_matrix(np.asarray(R_delta, float)).as_euler(_EULER, degrees=True)
    return np.array([-a[0], a[1], a[2]])


def apply_perturbation(cam2world: np.ndarray, angles_deg: np.ndarray, translation_m: np.ndarray) -> np.ndarray:
    T = np.array(cam2world, dtype=np.float64)
    T[:3, :3] = T[:3, :3] @ rotation_delta(*angles_deg)
    T[:3, 3] = T[:3, 3] + np.asarray(translation_m, float)
    return T


def perturbation_between(planned: np.ndarray, perturbed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (angles_deg (3,), translation_m (3,)) that turn `planned` into `perturbed`."""
    planned, perturbed = np.asarray(planned, float), np.asarray(perturbed, float)
    return rotation_delta_angles(planned[:3, :3].T @ perturbed[:3, :3]), perturbed[:3, 3] - planned[:3, 3]


def sample_perturbation(rng: np.random.Generator, cfg: PerturbConfig, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """One draw of (angles_deg (3,), translation_m (3,)) with the configured magnitudes."""
    rot = np.asarray(cfg.rotation_deg, float) * scale
    tr = np.asarray(cfg.translation_m, float) * scale
    if cfg.distribution == "gaussian":
        return rng.standard_normal(3) * rot, rng.standard_normal(3) * tr
    if cfg.distribution == "uniform":
        return rng.uniform(-1, 1, 3) * rot, rng.uniform(-1, 1, 3) * tr
    raise ValueError(f"perturb.distribution must be 'gaussian' or 'uniform', got '{cfg.distribution}'")


def perturbation_track(n: int, step_m: float, cfg: PerturbConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Smooth perturbations for n dense poses `step_m` apart (one look-around step counts as
    one step): (angles_deg (n, 3), translation_m (n, 3)). Each channel is
    sqrt(1 - j^2) * slow + j * fast, with slow and fast unit-std smooth noise of 1/e
    autocorrelation length correlation_length_m and jitter_length_m and j = jitter_fraction,
    times the channel's magnitude (so its std is the magnitude, as for the independent draw)."""
    from .trajectory import smooth_noise

    mags = np.concatenate([np.asarray(cfg.rotation_deg, float), np.asarray(cfg.translation_m, float)])
    j = float(cfg.jitter_fraction)
    track = np.empty((n, 6))
    for c in range(6):
        slow = smooth_noise(n, cfg.correlation_length_m / step_m, rng)
        fast = smooth_noise(n, cfg.jitter_length_m / step_m, rng)
        track[:, c] = mags[c] * (np.sqrt(max(1.0 - j * j, 0.0)) * slow + j * fast)
    return track[:, :3], track[:, 3:]


@dataclass
class SmoothPerturbation:
    """The smooth process applied to a dense trajectory: perturbed cam2world (N, 4, 4) and
    the per-pose angles_deg (N, 3) and translation_m (N, 3) that made them."""

    cam2world: np.ndarray
    angles_deg: np.ndarray
    translation_m: np.ndarray

    def at(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.angles_deg[i], self.translation_m[i]


def smooth_perturbation(planned_cam2world: np.ndarray, step_m: float, cfg: PerturbConfig,
                        rng: np.random.Generator) -> Optional[SmoothPerturbation]:
    """The perturbed dense trajectory in mode "smooth" (None when perturbation is off or in
    mode "independent": keyframes are then chosen on the planned poses)."""
    if not cfg.enabled or cfg.mode != "smooth":
        return None
    planned = np.asarray(planned_cam2world, np.float64).reshape(-1, 4, 4)
    angles, dt = perturbation_track(len(planned), step_m, cfg, rng)
    # apply_perturbation for every pose at once (R' = R @ R_delta, t' = t + dt)
    R_delta = Rotation.from_euler(_EULER, np.column_stack([-angles[:, 0], angles[:, 1], angles[:, 2]]),
                                  degrees=True).as_matrix().reshape(-1, 3, 3)
    T = planned.copy()
    T[:, :3, :3] = planned[:, :3, :3] @ R_delta
    T[:, :3, 3] += dt
    return SmoothPerturbation(T, angles, dt)


def valid_depth_fraction(depth_m: np.ndarray, cfg: PerturbConfig) -> float:
    d = np.asarray(depth_m)
    return float(np.mean((d >= cfg.min_depth_m) & (d <= cfg.max_depth_m)))


def frame_rejection(rgb: np.ndarray, depth_m: np.ndarray, cfg: PerturbConfig) -> Optional[str]:
    """Why a rendered frame is unusable (a reason key), or None when it passes."""
    d = np.asarray(depth_m)
    valid = (d >= cfg.min_depth_m) & (d <= cfg.max_depth_m)
    if valid.mean() < cfg.min_valid_depth_fraction or not valid.any():
        return "valid_depth"
    if cfg.min_median_depth_m > 0 and float(np.median(d[valid])) < cfg.min_median_depth_m:
        return "median_depth"
    if cfg.max_near_share < 1 and float(np.mean(valid & (d < cfg.near_depth_m))) > cfg.max_near_share:
        return "near_pixels"
    if cfg.min_grey_std > 0:
        from .quality import grey_std

        if grey_std(rgb) < cfg.min_grey_std:
            return "blank"
    return None


REJECTION_REASONS = ("clearance", "valid_depth", "median_depth", "near_pixels", "blank")


@dataclass
class PerturbedKeyframe:
    cam2world: np.ndarray  # the accepted pose
    angles_deg: np.ndarray  # (yaw, pitch, roll) applied
    translation_m: np.ndarray  # world-frame offset applied
    rgb: np.ndarray
    depth_m: np.ndarray
    tries: int  # draws made (rejections = tries - 1 when accepted)
    fallback: bool  # every draw was rejected; the planned pose was used
    rejections: dict  # reason -> count


def perturb_and_render(planned: np.ndarray, rng: np.random.Generator, cfg: PerturbConfig,
                       clearance: Callable[[np.ndarray], float],
                       render: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                       smooth: Optional[tuple[np.ndarray, np.ndarray]] = None,
                       rejections: Optional[dict] = None, dropped: Optional[dict] = None) -> Optional[PerturbedKeyframe]:
    """Perturb `planned` until a pose passes the checks; render it.

    smooth: this keyframe's (angles_deg, translation_m) from `perturbation_track` (mode
    "smooth"): tried as it is, then halved. Without it, independent draws from `rng`.
    clearance(point (3,)) -> metres to the nearest geometry (0 when inside);
    render(cam2world) -> (rgb, depth_m). rejections: a dict that receives the count of
    rejected candidates by reason (REJECTION_REASONS); dropped: one that receives, when the
    keyframe is dropped, the reason its last candidate (the planned pose) failed. Returns None
    when neither a perturbed pose nor the planned pose passes (the caller drops the keyframe)."""
    rejections = {} if rejections is None else rejections
    last = None

    def check(T):
        nonlocal last
        if clearance(T[:3, 3]) < cfg.min_clearance_m:
            why = "clearance"
        else:
            rgb, depth = render(T)
            why = frame_rejection(rgb, depth, cfg)
            if why is None:
                return rgb, depth
        rejections[why] = rejections.get(why, 0) + 1
        last = why
        return None

    if smooth is not None:
        draws = [(np.asarray(smooth[0], float) * f, np.asarray(smooth[1], float) * f) for f in (1.0, 0.5)]
    else:
        draws = (sample_perturbation(rng, cfg) for _ in range(max(1, cfg.max_tries)))
    tries = 0
    if cfg.enabled:
        for tries, (angles, dt) in enumerate(draws, start=1):
            T = apply_perturbation(planned, angles, dt)
            out = check(T)
            if out is not None:
                return PerturbedKeyframe(T, angles, dt, out[0], out[1], tries, False, rejections)
    T = np.array(planned, dtype=np.float64)
    out = check(T)
    if out is None:
        if dropped is not None:
            dropped[last] = dropped.get(last, 0) + 1
        return None
    return PerturbedKeyframe(T, np.zeros(3), np.zeros(3), out[0], out[1], tries + 1, cfg.enabled, rejections)
