"""Start/goal sampling from the semantic annotations.

Navigable points are drawn from the simulator's main island and assigned to regions (rooms) with
`sim.region_of`; a start is drawn region-first (so large rooms do not dominate), a goal from a
different region (and floor, if asked), and the pair is kept when its geodesic distance is at
least `min_geodesic_m` (the paper: 10 m). Queries are bounded by `max_tries`; a scene that
cannot give a pair raises `NoValidPair` with the reason, which the driver records as a skip.
Floors are the simulator's (`floor_heights`, one rule: datagen.sim.floors). Uses only the
Simulator interface. Must not import torch.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import StartGoalConfig
from .sim.floors import floor_index  # noqa: F401  (the one floor rule; re-exported for callers)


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


def scene_floor_levels(sim, rng: np.random.Generator | None = None) -> np.ndarray:
    """Floor heights of the scene (the simulator's, `Simulator.floor_heights`). `rng` is unused:
    floors are a property of the scene; it stays for the generator's call."""
    return np.asarray(sim.floor_heights(), dtype=np.float64)


def region_candidates(sim, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) navigable points and their region ids (-1 = outside every annotated region)."""
    pts = sim.sample_navigable(n, rng, main_island=True)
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
