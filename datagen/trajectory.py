"""Planned path -> dense camera trajectory -> keyframes. Pure numpy/scipy, no simulator.

The planner gives floor-level waypoints (metres, world Y-up). They become camera poses at a
fixed arc-length step: the camera stands `camera_height_m` above the (smoothed) floor of the
path with smooth height noise, so stairs are followed; it looks along the path a little ahead
(look-ahead), with the heading smoothed and its rate bounded per metre of path, a slight pitch
with smooth noise, and optional in-place look-around sweeps. Keyframes are the poses where the
camera has moved `tau` metres or turned a threshold angle since the previous keyframe.

Poses are camera-to-world 4x4 float64, OpenCV axes (x right, y down, z forward). Yaw 0 looks
along world +z, positive yaw turns towards +x (right-handed about world up: a left turn);
positive pitch looks up.
Must not import torch or any simulator.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
from scipy.ndimage import gaussian_filter1d

from slamformer.core.geometry import rotation_angle_deg

from .config import TrajectoryConfig


@dataclass
class CameraTrajectory:
    """Dense planned poses. cam2world (N, 4, 4); floor_points (N, 3) the path point under each
    pose; arclength (N,) metres along the path (constant during a look-around sweep);
    look_around (N,) bool, True for the poses of an in-place sweep."""

    cam2world: np.ndarray
    floor_points: np.ndarray
    arclength: np.ndarray
    look_around: np.ndarray

    def __len__(self) -> int:
        return int(self.cam2world.shape[0])


def look_rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray | float = 0.0) -> np.ndarray:
    """Camera-to-world rotations (..., 3, 3) in OpenCV axes from yaw/pitch/roll in radians.

    The optical axis (camera z) is (cos p sin y, sin p, cos p cos y); camera y points down in
    the vertical plane through the optical axis; roll then turns the image about the optical
    axis."""
    yaw, pitch, roll = np.broadcast_arrays(np.asarray(yaw, float), np.asarray(pitch, float), np.asarray(roll, float))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    z = np.stack([cp * sy, sp, cp * cy], axis=-1)
    y0 = np.stack([sp * sy, -cp, sp * cy], axis=-1)
    x0 = np.cross(y0, z)
    cr, sr = np.cos(roll)[..., None], np.sin(roll)[..., None]
    x = cr * x0 + sr * y0
    y = -sr * x0 + cr * y0
    return np.stack([x, y, z], axis=-1)


def resample_polyline(points: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every `step` metres of 3D arc length along a polyline (first and last kept).
    Returns (K, 3) points and their arc lengths (K,)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
        raise ValueError(f"a path needs at least 2 waypoints of 3 coordinates, got shape {points.shape}")
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])  # repeated waypoints would break interpolation
    points = points[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    total = cum[-1]
    if total <= 0:
        raise ValueError("path has zero length")
    n = max(2, int(np.floor(total / step)) + 1)
    s = np.arange(n) * step
    if total - s[-1] > 1e-6:
        s = np.append(s, total)
    out = np.stack([np.interp(s, cum, points[:, k]) for k in range(3)], axis=1)
    return out, s


def smooth_noise(n: int, correlation_samples: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-std noise (n,) that varies over about `correlation_samples` samples
    (Gaussian-filtered white noise, renormalised)."""
    if n <= 1:
        return np.zeros(n)
    sigma = max(correlation_samples / 2.0, 0.5)
    pad = int(4 * sigma) + 1
    w = gaussian_filter1d(rng.standard_normal(n + 2 * pad), sigma, mode="wrap")[pad:pad + n]
    std = w.std()
    return (w - w.mean()) / std if std > 0 else np.zeros(n)


def _rate_limit(angles: np.ndarray, max_step: float) -> np.ndarray:
    out = np.empty_like(angles)
    out[0] = angles[0]
    for i in range(1, len(angles)):
        out[i] = out[i - 1] + np.clip(angles[i] - out[i - 1], -max_step, max_step)
    return out


def plan_camera_trajectory(waypoints: np.ndarray, cfg: TrajectoryConfig, rng: np.random.Generator,
                           free_view: Optional[Callable[[np.ndarray, float], float]] = None) -> CameraTrajectory:
    """Dense camera poses along floor-level `waypoints` (M, 3) (see the module docstring).

    free_view(eye (3,), yaw) -> metres of free space in front of a level camera at `eye` looking
    at heading `yaw` (radians): with it, the heading turns away (up to 30 degrees) from walls
    nearer than cfg.avoid_wall_view_m, and look-around sweeps turn towards open space and only as
    far as cfg.look_around_min_free_m stays free (none where no side is open); without it the
    camera ignores the scene."""
    step = cfg.step_m
    floor, s = resample_polyline(waypoints, step)
    n = len(floor)
    # The floor height of a straight path over stairs is already a ramp; smoothing over ~0.5 m
    # removes the kinks where stairs start and end (the camera would pitch sharply there).
    floor_y = gaussian_filter1d(floor[:, 1], max(0.25 / step, 0.5), mode="nearest")
    height = cfg.camera_height_m + cfg.height_jitter_m * smooth_noise(n, cfg.height_jitter_length_m / step, rng)
    eye = np.column_stack([floor[:, 0], floor_y + height, floor[:, 2]])

    # Heading: towards the path point lookahead_m ahead (horizontal), smoothed, rate-limited.
    ahead = np.minimum(np.arange(n) + max(1, int(round(cfg.lookahead_m / step))), n - 1)
    d = floor[ahead] - floor
    dh = np.hypot(d[:, 0], d[:, 2])
    target = np.arctan2(d[:, 0], d[:, 2])
    valid = dh > 1e-6
    if not valid.any():  # a purely vertical path: keep one heading
        target[:] = 0.0
    else:
        idx = np.where(valid, np.arange(n), -1)
        idx = np.maximum.accumulate(idx)
        idx[idx < 0] = np.argmax(valid)
        target = target[idx]
    target = np.unwrap(target)
    if free_view is not None and cfg.avoid_wall_view_m > 0:
        target = target + _open_view_offsets(eye, target, free_view, cfg, step)
    target = gaussian_filter1d(target, max(cfg.heading_smoothing_m / step, 0.5), mode="nearest")
    yaw = _rate_limit(target, np.radians(cfg.max_yaw_deg_per_m) * step)

    # Pitch: base tilt + smooth noise + a share of the stair slope (look up/down the stairs).
    slope = np.arctan2(np.gradient(floor_y, s), np.ones(n))
    pitch = np.radians(cfg.pitch_deg) + np.radians(cfg.pitch_jitter_deg) * smooth_noise(n, 2.0 / step, rng) \
        + cfg.stair_pitch_gain * slope
    roll = np.zeros(n)
    look = np.zeros(n, bool)

    if cfg.look_around_every_m > 0:
        eye, floor, s, yaw, pitch, roll, look = _insert_look_arounds(eye, floor, s, yaw, pitch, roll, cfg, rng,
                                                                     free_view)

    T = np.tile(np.eye(4), (len(eye), 1, 1))
    T[:, :3, :3] = look_rotation(yaw, pitch, roll)
    T[:, :3, 3] = eye
    return CameraTrajectory(T, floor, s, look)


_VIEW_OFFSETS_DEG = (0.0, -10.0, 10.0, -20.0, 20.0, -30.0, 30.0)


def _open_view_offsets(eye: np.ndarray, target: np.ndarray, free_view, cfg: TrajectoryConfig, step: float) -> np.ndarray:
    """Heading offsets (radians, per dense pose) that turn the view away from a wall closer than
    cfg.avoid_wall_view_m: where the view along the path is that close (passing a door at an
    angle, turning round a wall end), the smallest offset of up to 30 degrees whose view is
    free enough (or the freest one). Evaluated every 0.1 m of path and interpolated; smoothed
    and rate-limited with the heading afterwards."""
    n = len(target)
    every = max(1, int(round(0.1 / step)))
    at = np.unique(np.append(np.arange(0, n, every), n - 1))
    off = np.zeros(len(at))
    for k, i in enumerate(at):
        ahead = free_view(eye[i], target[i])
        if ahead >= cfg.avoid_wall_view_m:
            continue
        best = (ahead, 0.0)  # an offset only where it is freer
        for d in _VIEW_OFFSETS_DEG[1:]:
            f = free_view(eye[i], target[i] + np.radians(d))
            if f >= cfg.avoid_wall_view_m:
                best = (np.inf, d)
                break
            if f > best[0]:
                best = (f, d)
        off[k] = np.radians(best[1])
    return np.interp(np.arange(n), at, off)


def _sweep_amplitude(amp: float, eye: np.ndarray, yaw0: float, free_view, min_free_m: float, step_deg: float) -> float:
    """The sweep amplitude (signed, radians) to use at `eye`: the drawn `amp` turned towards
    the side with free space and cut where the view would come nearer than min_free_m; 0 when
    neither side has a free view beyond one step."""
    best = 0.0
    for sign in (np.sign(amp), -np.sign(amp)):
        reach = 0.0
        for a in np.append(np.radians(np.arange(step_deg, np.degrees(abs(amp)), step_deg)), abs(amp)):
            if free_view(eye, yaw0 + sign * a) < min_free_m:
                break
            reach = a
        if reach >= abs(amp) - 1e-9:
            return float(sign * abs(amp))
        if reach > abs(best):
            best = float(sign * reach)
    return best if abs(best) >= np.radians(2 * step_deg) else 0.0


def _insert_look_arounds(eye, floor, s, yaw, pitch, roll, cfg: TrajectoryConfig, rng, free_view=None):
    """Insert in-place heading sweeps (0 -> +-A -> 0) at Poisson-spaced path positions."""
    total = s[-1]
    positions = []
    at = rng.exponential(cfg.look_around_every_m)
    while at < total - 0.5:
        positions.append(at)
        at += rng.exponential(cfg.look_around_every_m)
    if not positions:
        return eye, floor, s, yaw, pitch, roll, np.zeros(len(eye), bool)
    stops = np.searchsorted(s, positions)
    track = {"eye": eye, "floor": floor, "s": s, "yaw": yaw, "pitch": pitch, "roll": roll}
    pieces = {k: [] for k in (*track, "look")}
    prev = 0
    for i in stops:
        i = int(min(i, len(s) - 1))
        for k, a in track.items():
            pieces[k].append(a[prev:i + 1])
        pieces["look"].append(np.zeros(i + 1 - prev, bool))
        amp = np.radians(cfg.look_around_yaw_deg) * rng.uniform(0.5, 1.0) * rng.choice([-1.0, 1.0])
        if free_view is not None:  # the draws above are made either way: one random stream
            amp = _sweep_amplitude(amp, eye[i], yaw[i], free_view, cfg.look_around_min_free_m, 10.0)
            if amp == 0.0:
                prev = i + 1
                continue
        m = max(2, int(np.ceil(abs(np.degrees(amp)) / cfg.look_around_step_deg)))
        sweep = amp * np.concatenate([np.arange(1, m + 1), np.arange(m - 1, 0, -1)]) / m
        # the camera stands still at pose i (position, floor point, arc length, pitch) and turns
        for k in ("eye", "floor", "s", "pitch"):
            pieces[k].append(np.repeat(track[k][i:i + 1], len(sweep), axis=0))
        pieces["yaw"].append(yaw[i] + sweep)
        pieces["roll"].append(np.zeros(len(sweep)))
        pieces["look"].append(np.ones(len(sweep), bool))
        prev = i + 1
    for k, a in track.items():
        pieces[k].append(a[prev:])
    pieces["look"].append(np.zeros(len(s) - prev, bool))
    return tuple(np.concatenate(pieces[k], axis=0) for k in (*track, "look"))


# Keyframe thresholds are compared after rounding both sides to this many decimals (nanometres,
# nano-degrees): a 10 degree turn computes as 9.999999999999975 degrees through arccos, and a
# pose exactly at the threshold must count as having reached it.
_THRESHOLD_DECIMALS = 9


def _reached(value: float, threshold: float) -> bool:
    return round(float(value), _THRESHOLD_DECIMALS) >= round(float(threshold), _THRESHOLD_DECIMALS)


def select_keyframes(cam2world: np.ndarray, translation_m: float, rotation_deg: float) -> np.ndarray:
    """Indices of keyframes: the first pose, then each pose that moved >= translation_m or
    turned >= rotation_deg relative to the previous keyframe (within 1e-9, see _reached), and
    the last pose."""
    cam2world = np.asarray(cam2world, dtype=np.float64)
    n = len(cam2world)
    if n == 0:
        return np.zeros(0, int)
    keys = [0]
    for i in range(1, n):
        last = cam2world[keys[-1]]
        moved = np.linalg.norm(cam2world[i, :3, 3] - last[:3, 3])
        turned = rotation_angle_deg(last[:3, :3].T @ cam2world[i, :3, :3])
        if _reached(moved, translation_m) or _reached(turned, rotation_deg):
            keys.append(i)
    if keys[-1] != n - 1:
        keys.append(n - 1)
    return np.asarray(keys, dtype=int)
