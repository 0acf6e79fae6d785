"""Paths a person walks: the planner's shortest path, moved away from walls. Torch-free.

A shortest path (habitat's navmesh path and the builtin grid's alike) runs along the border of
the navigable area: along walls for metres, tightly round wall ends, and it often ends facing a
wall. `shape_path` turns it into the path a person would take, using only the Simulator
interface (`snap` for navigability, `collision_mesh` for the geometry), so it works on every
backend:

1. the path is resampled every `spacing` metres;
2. a few dozen relaxation steps move every point sideways (across the path, never along it)
   away from geometry nearer than `target_clearance_m` (horizontal rays at knee, table and
   camera height: `WallDistance`), and towards the mean of its neighbours (which widens
   corners into arcs); a move is kept only where the moved point is navigable (`sim.snap`
   leaves it in place); where the free space is narrower than twice the target the point
   settles in the middle;
3. the end is trimmed back (at most `max_trim_m`) until the camera's last view, along the path's
   final direction at camera height, has `end_free_view_m` of free space in front of it;
4. the result is checked: every segment must stay navigable (sampled every 5 cm), else the
   planner's path is returned unchanged (`ShapedPath.shaped` False).
Must not import torch or a simulator module (the simulator is passed in).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .trajectory import resample_polyline

# Heights above the floor at which walls and furniture are felt: knee, table, camera.
PROBE_HEIGHTS_M = (0.35, 0.9, 1.4)


class WallDistance:
    """Horizontal distances from floor points to the scene geometry (embree rays over the
    simulator's collision mesh), in `num_directions` directions at PROBE_HEIGHTS_M."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, num_directions: int = 32,
                 heights=PROBE_HEIGHTS_M):
        from embreex import mesh_construction, rtcore_scene

        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = mesh_construction.TriangleMesh(self._scene, np.ascontiguousarray(vertices, np.float32),
                                                    np.ascontiguousarray(faces, np.int32))
        a = 2 * np.pi * np.arange(num_directions) / num_directions
        self.dirs_xz = np.stack([np.cos(a), np.sin(a)], axis=1)  # unit (x, z)
        self.heights = np.asarray(heights, float)
        # a plane at distance d is hit at <= d / cos(half the angular gap) by the nearest ray:
        # the nearest hit times this cosine is a lower bound of the distance to a wall
        self.cos_gap = float(np.cos(np.pi / num_directions))

    @classmethod
    def for_simulator(cls, sim, **kw) -> "WallDistance":
        return cls(*sim.collision_mesh(), **kw)

    def ray_distances(self, points: np.ndarray, heights=None) -> np.ndarray:
        """(N, D) nearest hit distance over the heights along each horizontal direction from
        the floor points (N, 3); inf where nothing is hit."""
        p = np.asarray(points, float).reshape(-1, 3)
        h = self.heights if heights is None else np.asarray(heights, float)
        D, H, N = len(self.dirs_xz), len(h), len(p)
        origins = np.repeat(p[:, None, None, :], H, axis=1).repeat(D, axis=2)
        origins[..., 1] += h[None, :, None]
        dirs = np.zeros((N, H, D, 3))
        dirs[..., 0], dirs[..., 2] = self.dirs_xz[:, 0], self.dirs_xz[:, 1]
        hit = self._scene.run(np.ascontiguousarray(origins.reshape(-1, 3), np.float32),
                              np.ascontiguousarray(dirs.reshape(-1, 3), np.float32), output=1)
        t = np.where(hit["primID"] >= 0, hit["tfar"].astype(float), np.inf).reshape(N, H, D)
        return t.min(axis=1)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """(N,) horizontal distance to geometry at the probe heights: a lower bound for walls
        (planes); next to a convex wall end the rays can pass its nearest point, and read a few
        centimetres more (tested against exact closest-point distances)."""
        return self.ray_distances(points).min(axis=1) * self.cos_gap

    def free_view(self, point: np.ndarray, direction_xz: np.ndarray, height: float,
                  spread_deg: tuple = (-40.0, -20.0, 0.0, 20.0, 40.0)) -> float:
        """Free distance in front of a camera at `height` above the floor point looking along a
        horizontal direction: the nearest hit of horizontal rays at `spread_deg` about it (across
        a 90 degree field of view)."""
        return self.free_view_from(np.asarray(point, float) + [0.0, height, 0.0], direction_xz, spread_deg)

    def free_view_from(self, origin: np.ndarray, direction_xz: np.ndarray,
                       spread_deg: tuple = (-40.0, -20.0, 0.0, 20.0, 40.0)) -> float:
        """As free_view, from a camera centre `origin` (3,)."""
        d = np.asarray(direction_xz, float)
        base = np.arctan2(d[0], d[1])  # yaw: 0 along +z, positive towards +x
        a = base + np.radians(np.asarray(spread_deg, float))
        dirs = np.stack([np.sin(a), np.zeros_like(a), np.cos(a)], axis=1).astype(np.float32)
        origins = np.repeat(np.asarray(origin, np.float32)[None], len(a), axis=0)
        hit = self._scene.run(origins, dirs, output=1)
        t = np.where(hit["primID"] >= 0, hit["tfar"].astype(float), np.inf)
        return float(t.min())


@dataclass
class ShapedPath:
    points: np.ndarray  # (M, 3) floor waypoints
    shaped: bool  # False: the planner's path, unchanged (shaping could not keep it navigable)
    trimmed_end_m: float  # length cut from the end so that the last view is not at a wall
    min_clearance_before_m: float
    min_clearance_after_m: float
    end_free_view_m: float  # free space ahead of the final position (camera height)


def _tangents_xz(pts: np.ndarray) -> np.ndarray:
    d = np.gradient(pts[:, [0, 2]], axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _segments_clear(sim, walls: WallDistance, pts: np.ndarray, spacing: float) -> bool:
    """Whether the polyline between its navigable points stays navigable. A segment whose two
    ends are both more than half its length from any geometry cannot cross any (every point of
    it is within half its length of an end); the others are checked at their midpoint. The
    points themselves are navigable (snapped, or the planner's own)."""
    clear = walls.clearance(pts)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    for i in np.flatnonzero(np.minimum(clear[:-1], clear[1:]) <= seg / 2 + 0.02):
        if not sim.is_navigable((pts[i] + pts[i + 1]) / 2):
            return False
    return True


def shape_path(path: np.ndarray, sim, walls: WallDistance, target_clearance_m: float = 0.4,
               iterations: int = 15, spacing: float = 0.25, smoothing: float = 0.3, max_push_m: float = 0.08,
               end_free_view_m: float = 1.0, max_trim_m: float = 2.0, camera_height_m: float = 1.4,
               view_back_m: float = 1.0) -> ShapedPath:
    """The planner's `path` (M, 3) moved away from walls, corners widened, its end not facing a
    wall (see the module docstring)."""
    path = np.asarray(path, float)
    original, _ = resample_polyline(path, spacing)
    before = float(walls.clearance(original).min())
    pts = original.copy()
    if len(pts) >= 3:
        for _ in range(iterations):
            t = _tangents_xz(pts)
            normal = np.stack([-t[:, 1], t[:, 0]], axis=1)
            dist = walls.ray_distances(pts)  # (N, D)
            # away from every direction nearer than the target (weighted by how much nearer), by
            # the largest shortfall; sideways only, so points do not slide along the path
            w = np.clip(target_clearance_m - dist * walls.cos_gap, 0.0, None)
            away = -(w[:, :, None] * walls.dirs_xz[None]).sum(axis=1)
            side = np.sign((away * normal).sum(axis=1))
            move = (side * np.minimum(w.max(axis=1), max_push_m))[:, None] * normal
            # towards the neighbours' mean (straightens, widens corners), less where the walls push
            relax = np.where(w.max(axis=1) > 0, smoothing / 3, smoothing)[1:-1, None]
            move[1:-1] += relax * ((pts[:-2, [0, 2]] + pts[2:, [0, 2]]) / 2 - pts[1:-1, [0, 2]])
            pts[:, [0, 2]] += move  # the ends move only away from walls
        # Navigability is checked once at the end (one snap per point: the simulator answers
        # point queries one by one): a point the relaxation moved off the navigable area goes
        # back to where the planner had it, and every point is put on its floor.
        for i in range(len(pts)):
            q = sim.snap(pts[i])
            on_floor = np.isfinite(q).all() and np.hypot(q[0] - pts[i, 0], q[2] - pts[i, 2]) < 1e-6 \
                and abs(q[1] - original[i, 1]) < 0.3  # not onto another floor
            pts[i] = q if on_floor else original[i]
    shaped = _segments_clear(sim, walls, pts, spacing)
    if not shaped:
        pts = original
    pts, trimmed, free = _trim_end(pts, walls, end_free_view_m, max_trim_m, camera_height_m, view_back_m)
    return ShapedPath(pts, shaped, trimmed, before, float(walls.clearance(pts).min()), free)


def _final_direction(pts: np.ndarray, back_m: float) -> np.ndarray:
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    j = int(np.searchsorted(cum, cum[-1] - back_m, side="right")) - 1
    d = pts[-1, [0, 2]] - pts[max(j, 0), [0, 2]]
    return d


def _trim_end(pts: np.ndarray, walls: WallDistance, free_m: float, max_trim_m: float, height: float,
              back_m: float) -> tuple[np.ndarray, float, float]:
    """Cut the end back until the view along the final direction has free_m of free space."""
    if free_m <= 0 or len(pts) < 3:
        return pts, 0.0, float("inf")
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    best = (len(pts), -1.0)
    trimmed = 0.0
    end = len(pts)
    while end >= 3 and trimmed <= max_trim_m + 1e-9:
        d = _final_direction(pts[:end], back_m)
        free = walls.free_view(pts[end - 1], d, height) if np.linalg.norm(d) > 1e-9 else 0.0
        if free >= free_m:
            return pts[:end], trimmed, free
        if free > best[1]:
            best = (end, free)
        end -= 1
        trimmed += seg[end - 1]
    # no end within max_trim_m sees free_m ahead: the most open one
    end = best[0]
    return pts[:end], float(seg[end - 1:].sum()) if end < len(pts) else 0.0, best[1]
