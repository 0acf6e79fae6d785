"""Longer, truly multi-room routes: further goals chained onto a sampled start/goal path.
Torch-free; uses only the Simulator interface.

A single start/goal pair at least 10 m apart often crosses just two or three rooms. Where the
config asks for `min_regions`, `extend_route` keeps adding legs from the current end to a
navigable point of a region the route has not visited yet (regions drawn first, so large rooms
do not dominate; any floor, so scenes with stairs change floor more often), each leg
`leg_min_geodesic_m` to `leg_max_geodesic_m` long, until the route has visited `min_regions`
regions or `max_extra_goals` legs were added (or no unvisited region is reachable). Regions
visited are those of the route's points every REGION_STEP_M metres (`sim.region_of`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import StartGoalConfig

REGION_STEP_M = 0.25
# a new leg may not leave along (nearly) the way the route arrived: the angle between the leg's
# first metre and the reversed last metre must be at least acos(0.5) = 60 degrees (turns up to
# 120 degrees)
MAX_TURN_COS = 0.5
TRIES_PER_REGION = 8  # candidate goals tried per unvisited region


def _direction(path: np.ndarray, length_m: float) -> np.ndarray:
    """Unit horizontal direction from path[0] to the point `length_m` along the path."""
    p = np.asarray(path, float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    k = int(np.searchsorted(np.cumsum(seg), length_m)) + 1
    d = p[min(k, len(p) - 1)] - p[0]
    d[1] = 0.0
    n = np.linalg.norm(d)
    return d / n if n > 1e-9 else d


def regions_along(sim, path: np.ndarray, step: float = REGION_STEP_M) -> list[int]:
    """Annotated regions (>= 0) of the polyline's points every `step` metres, in order of first
    visit."""
    from .trajectory import resample_polyline

    pts, _ = resample_polyline(np.asarray(path, float), step) if len(path) >= 2 else (np.asarray(path, float), None)
    seen: dict[int, None] = {}
    for p in pts:
        r = int(sim.region_of(p))
        if r >= 0:
            seen.setdefault(r, None)
    return list(seen)


@dataclass
class Route:
    path: np.ndarray  # (M, 3) waypoints of the whole route
    goals: list = field(default_factory=list)  # (3,) each: the first goal, then the chained ones
    regions: list = field(default_factory=list)  # regions visited, in order


def extend_route(sim, rng: np.random.Generator, path: np.ndarray, goal: np.ndarray,
                 candidates: tuple[np.ndarray, np.ndarray], cfg: StartGoalConfig) -> Route:
    """`path` (to `goal`) with further legs chained on (see the module docstring)."""
    path = np.asarray(path, float)
    route = Route(path, [np.asarray(goal, float)], regions_along(sim, path))
    if cfg.min_regions <= 0:
        return route
    pts, regions = candidates
    for _ in range(cfg.max_extra_goals):
        if len(route.regions) >= cfg.min_regions:
            break
        fresh = np.setdiff1d(np.unique(regions[regions >= 0]), route.regions)
        if len(fresh) == 0:
            break
        end = route.path[-1]
        arrival = _direction(route.path[::-1], 1.0)  # backwards along the last metre
        leg, fallback = None, (np.inf, None)
        for r in rng.permutation(fresh):
            idx = np.flatnonzero(regions == r)
            for j in rng.permutation(idx)[:TRIES_PER_REGION]:
                if np.linalg.norm(pts[j] - end) > cfg.leg_max_geodesic_m:
                    continue  # a path is never shorter than the straight line: no query needed
                cand = np.asarray(sim.shortest_path(end, pts[j]), float)
                if len(cand) < 2:
                    continue
                d = float(np.linalg.norm(np.diff(cand, axis=0), axis=1).sum())  # the geodesic distance
                if not cfg.leg_min_geodesic_m <= d <= cfg.leg_max_geodesic_m:
                    continue
                # no turning back on the spot where the scene allows: a person walks on
                back = float(_direction(cand, 1.0) @ arrival)
                if back < MAX_TURN_COS:
                    leg = cand
                    break
                if back < fallback[0]:
                    fallback = (back, cand)
            if leg is not None:
                break
        if leg is None:  # a dead end (every way on goes back): the least sharp turn
            leg = fallback[1]
        if leg is None:
            break
        route.path = np.concatenate([route.path, leg[1:]], axis=0)
        route.goals.append(leg[-1].copy())
        for r in regions_along(sim, leg):
            if r not in route.regions:
                route.regions.append(r)
    return route
