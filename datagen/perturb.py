"""Random keyframe perturbations with rejection, and rendering at the accepted pose.

A perturbation is a camera-frame rotation (yaw about the camera's up axis, right-handed, so
positive turns left like the trajectory's yaw about world up; pitch about the camera x axis,
positive looks up; roll about the optical axis), applied as R' = R @ R_delta, and a world-frame translation t' = t + dt.
A drawn pose is rejected and redrawn when the camera centre is too close to (or inside)
geometry or when too little of its render has valid depth; the render of the accepted pose is
kept, so each keyframe is rendered once per draw. Must not import torch.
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


def valid_depth_fraction(depth_m: np.ndarray, cfg: PerturbConfig) -> float:
    d = np.asarray(depth_m)
    return float(np.mean((d >= cfg.min_depth_m) & (d <= cfg.max_depth_m)))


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
                       render: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]) -> Optional[PerturbedKeyframe]:
    """Draw perturbations of `planned` until one passes the checks; render it.

    clearance(point (3,)) -> metres to the nearest geometry (0 when inside);
    render(cam2world) -> (rgb, depth_m). Returns None when neither a perturbed pose nor the
    planned pose passes (the caller drops the keyframe)."""
    rejections = {"clearance": 0, "valid_depth": 0}

    def check(T):
        if clearance(T[:3, 3]) < cfg.min_clearance_m:
            rejections["clearance"] += 1
            return None
        rgb, depth = render(T)
        if valid_depth_fraction(depth, cfg) < cfg.min_valid_depth_fraction:
            rejections["valid_depth"] += 1
            return None
        return rgb, depth

    tries = 0
    if cfg.enabled:
        for tries in range(1, max(1, cfg.max_tries) + 1):
            angles, dt = sample_perturbation(rng, cfg)
            T = apply_perturbation(planned, angles, dt)
            out = check(T)
            if out is not None:
                return PerturbedKeyframe(T, angles, dt, out[0], out[1], tries, False, rejections)
    T = np.array(planned, dtype=np.float64)
    out = check(T)
    if out is None:
        return None
    return PerturbedKeyframe(T, np.zeros(3), np.zeros(3), out[0], out[1], tries + 1, cfg.enabled, rejections)
