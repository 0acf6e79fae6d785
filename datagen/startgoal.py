"""Start/goal sampling from the semantic annotations, and the floors of a scene.

Navigable points are drawn from the simulator and assigned to regions (rooms) with
`sim.region_of`; a start is drawn region-first (so large rooms do not dominate), a goal from a
different region (and floor, if asked), and the pair is kept when its geodesic distance is at
least `min_geodesic_m` (the paper: 10 m). Queries are bounded by `max_tries`; a scene that
cannot give a pair raises `NoValidPair` with the reason, which the driver records as a skip.
Must not import torch.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import StartGoalConfig

FLOOR_SEPARATION_M = 1.0  # walkable heights further apart than this are different floors


class NoValidPair(RuntimeError):
    """No start/goal pair satisfies the constraints; the message is the recorded reason."""


@dataclass
class StartGoal:
    start: np.ndarray
    goal: np.ndarray
    geodesic_m: float
    start_region: int
    goal_region: int
    start_floor: int
    goal_floor: int
    tries: int


def floor_levels(heights: np.ndarray, min_share: float = 0.03) -> np.ndarray:
    """Floor heights (sorted) from the heights of many navigable points: 5 cm bins holding at
    least `min_share` of the points (stairs spread thinly over many bins and drop out), then
    bins closer than FLOOR_SEPARATION_M merged into one floor at their weighted mean."""
    h = np.asarray(heights, float)
    if h.size == 0:
        return np.zeros(1)
    bins = np.round(h / 0.05).astype(int)
    vals, counts = np.unique(bins, return_counts=True)
    keep = counts >= max(1, min_share * h.size)
    if not keep.any():
        keep = counts == counts.max()
    vals, counts = vals[keep] * 0.05, counts[keep]
    levels, group, weight = [], [vals[0]], [counts[0]]
    for v, c in zip(vals[1:], counts[1:]):
        if v - group[-1] > FLOOR_SEPARATION_M:
            levels.append(np.average(group, weights=weight))
            group, weight = [], []
        group.append(v)
        weight.append(c)
    levels.append(np.average(group, weights=weight))
    return np.asarray(levels)


def floor_index(y: float | np.ndarray, levels: np.ndarray) -> np.ndarray | int:
    """Index of the floor level nearest to floor height(s) y."""
    y = np.asarray(y, float)
    idx = np.abs(y[..., None] - np.asarray(levels, float)).argmin(axis=-1)
    return int(idx) if idx.ndim == 0 else idx


def sample_main_island(sim, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) navigable points on the largest connected walkable area when the simulator can
    say which that is (the builtin NavGrid numbers islands by area); otherwise anywhere.
    Furniture tops and other small islands cannot reach anything, so they waste queries."""
    navgrid = getattr(sim, "navgrid", None)
    if navgrid is not None and navgrid.num_islands > 0:
        return navgrid.sample_navigable(n, rng, island_index=0)
    return sim.sample_navigable(n, rng)


def scene_floor_levels(sim, rng: np.random.Generator, n: int = 2000) -> np.ndarray:
    """Floor heights of the scene: the simulator's own when it has them, else estimated from
    navigable samples."""
    levels = getattr(getattr(sim, "navgrid", None), "floor_heights", None)
    if levels is not None and len(levels):
        return np.asarray(levels, float)
    return floor_levels(sample_main_island(sim, n, rng)[:, 1])


def region_candidates(sim, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) navigable points and their region ids (-1 = outside every annotated region)."""
    pts = sample_main_island(sim, n, rng)
    return pts, np.array([sim.region_of(p) for p in pts], dtype=int)


def sample_start_goal(sim, rng: np.random.Generator, cfg: StartGoalConfig, levels: np.ndarray,
                      candidates: tuple[np.ndarray, np.ndarray] | None = None) -> StartGoal:
    """One start/goal pair satisfying `cfg` (see the module docstring); raises NoValidPair."""
    pts, regions = candidates if candidates is not None else region_candidates(sim, rng, cfg.candidates)
    if cfg.require_different_regions:
        keep = regions >= 0
        if keep.sum() < 2:
            raise NoValidPair(f"only {int(keep.sum())} of {len(pts)} navigable samples lie in an annotated region")
        pts, regions = pts[keep], regions[keep]
    floors = floor_index(pts[:, 1], levels) if len(pts) else np.zeros(0, int)
    floors = np.atleast_1d(floors)
    unique_regions = np.unique(regions)
    if cfg.require_different_regions and len(unique_regions) < 2:
        raise NoValidPair(f"navigable samples cover only {len(unique_regions)} region(s); start and goal must differ")
    if cfg.require_floor_change and len(np.unique(floors)) < 2:
        raise NoValidPair("the scene has a single floor but start_goal.require_floor_change is set")
    best = 0.0
    tries = 0
    while tries < cfg.max_tries:
        r = rng.choice(unique_regions)
        in_r = np.flatnonzero(regions == r)
        i = int(rng.choice(in_r))
        ok = np.ones(len(pts), bool)
        ok[i] = False
        if cfg.require_different_regions:
            ok &= regions != regions[i]
        if cfg.require_floor_change:
            ok &= floors != floors[i]
        if cfg.max_geodesic_m > 0:  # geodesic >= euclidean: farther points can never qualify
            ok &= np.linalg.norm(pts - pts[i], axis=1) <= cfg.max_geodesic_m
        if not ok.any():
            tries += 1
            continue
        j = int(rng.choice(np.flatnonzero(ok)))
        tries += 1
        d = float(sim.geodesic_distance(pts[i], pts[j]))
        if not np.isfinite(d):
            continue
        best = max(best, d)
        if d >= cfg.min_geodesic_m and (cfg.max_geodesic_m <= 0 or d <= cfg.max_geodesic_m):
            return StartGoal(pts[i].copy(), pts[j].copy(), d, int(regions[i]), int(regions[j]),
                             int(floors[i]), int(floors[j]), tries)
    rng_txt = f">= {cfg.min_geodesic_m:g} m" + (f" and <= {cfg.max_geodesic_m:g} m" if cfg.max_geodesic_m > 0 else "")
    extra = (" in different regions" if cfg.require_different_regions else "") + \
        (" on different floors" if cfg.require_floor_change else "")
    raise NoValidPair(f"no start/goal pair with geodesic {rng_txt}{extra} after {tries} tries "
                      f"(longest reachable pair found: {best:.1f} m)")
