"""Floors of a scene: the one rule every backend and every caller uses. Pure numpy.

A floor is a large flat navigable area: `floor_levels` takes the heights of navigable surface
pieces and their horizontal areas (the builtin NavGrid's cells; points sampled uniformly over
habitat's navmesh) and returns the heights of the largest flat areas at least `separation`
(the agent height) apart. Stairs spread over many height bins and drop out. `floor_index`
assigns a height to the nearest of those levels.
"""
from __future__ import annotations

import numpy as np

FLOOR_BIN_M = 0.1  # height histogram bin for finding floors
MIN_FLOOR_AREA_M2 = 1.0  # a floor level is at least this large (or the largest flat area)
MIN_FLOOR_SHARE = 0.05  # ... and at least this share of the largest bin's area


def floor_levels(heights: np.ndarray, areas: np.ndarray | float, separation: float) -> np.ndarray:
    """Heights (ascending) of the largest flat navigable areas at least `separation` apart.

    heights (N,): world y of navigable surface pieces; areas: their horizontal areas in m^2
    (one number when all are equal). Each level is the area-weighted median height of its bin."""
    y = np.asarray(heights, dtype=np.float64).reshape(-1)
    if len(y) == 0:
        return np.zeros(0)
    w = np.broadcast_to(np.asarray(areas, dtype=np.float64), y.shape)
    base = float(y.min())
    b = np.floor((y - base) / FLOOR_BIN_M).astype(np.int64)
    area = np.bincount(b, weights=w)
    min_area = min(max(MIN_FLOOR_AREA_M2, MIN_FLOOR_SHARE * area.max()), area.max())
    levels: list[float] = []
    for k in np.argsort(-area, kind="stable"):
        if area[k] < min_area:
            break
        centre = base + (k + 0.5) * FLOOR_BIN_M
        if all(abs(centre - lv) >= separation for lv in levels):
            levels.append(_weighted_median(y[b == k], w[b == k]))
    return np.sort(np.array(levels))


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values, kind="stable")
    cum = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cum, 0.5 * cum[-1])])


def floor_index(y: float | np.ndarray, levels: np.ndarray) -> np.ndarray | int:
    """Index of the floor level nearest to height(s) y (an int for a scalar y); 0 when the
    scene has no level at all (a single implicit floor)."""
    levels = np.asarray(levels, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64)
    if len(levels) == 0:
        idx = np.zeros(y.shape, dtype=np.int64)
    else:
        idx = np.abs(y[..., None] - levels).argmin(axis=-1)
    return int(idx) if idx.ndim == 0 else idx
