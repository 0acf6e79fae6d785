"""Rasterise a triangle mesh into a multi-layer height field of walkable surfaces. Torch-free.

This is the voxelisation half of navigation (`datagen.sim.navigation` builds the walkable graph
on top of it). It follows Recast's design (the library behind habitat-sim's navmesh): every
triangle is rasterised conservatively into the vertical columns of an XZ grid (cell_size wide)
as a solid span [ymin, ymax] per column it touches; overlapping spans of a column merge; the top
of a merged span is a floor candidate when a walkable triangle (slope <= max_slope, by its
winding's normal) reaches within max_climb of that top; it is a walkable surface when the free
gap up to the next span is at least agent_height.

Why rasterise rather than cast vertical rays: a vertical ray never hits a vertical wall sheet
(real scans have walls without tops), so rays alone see floors that run under walls. Column
rasterisation sees every triangle that enters a column, walls included.

The y-range of a triangle inside a column is exact: the clipped polygon's vertices are the
triangle's vertices inside the cell square, the square's corners inside the triangle (on its
plane), and the crossings of triangle edges with the square's sides; the range is the min/max of
those. That per-(triangle, cell) test runs in a compiled numba kernel (a vectorised numpy
version took ~1 us per pair, a minute for a 2 M-triangle scan on a busy machine); everything
after it (merging, headroom) is vectorised numpy. Cells are closed squares widened by a hair,
so a wall lying exactly on a cell border blocks both cells: never an opening.

Must not import torch.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numba
import numpy as np

from slamformer.core.logs import progress

log = logging.getLogger(__name__)

# Candidate triangle-cell pairs per compiled chunk (outputs are ~32 bytes per pair).
_PAIRS_PER_CHUNK = 4_000_000
# Beyond this many tests a scene is not a building at this cell size (a 2 M-triangle scan needs ~10 M).
_MAX_PAIRS = 400_000_000
# Spans whose gap is below this merge: only numerically touching triangles (shared edges).
_MERGE_GAP = 1e-4


@dataclass
class GridSpec:
    """An XZ grid of square columns. Column (ix, iz) covers x in [origin_x + ix*cell_size, + cell_size)
    and z likewise; its flat id is ix * nz + iz."""

    origin_x: float
    origin_z: float
    cell_size: float
    nx: int
    nz: int

    @classmethod
    def covering(cls, lo_xz: np.ndarray, hi_xz: np.ndarray, cell_size: float) -> "GridSpec":
        # Cell centres on world multiples of cell_size (the same scene always gets the same grid):
        # walls at round coordinates then run through cell centres and block one column, not the
        # two they would touch on a cell border. One free column of margin on each side so
        # border cells have outside neighbours.
        ox = (np.floor(lo_xz[0] / cell_size) - 1.5) * cell_size
        oz = (np.floor(lo_xz[1] / cell_size) - 1.5) * cell_size
        nx = int(np.floor((hi_xz[0] - ox) / cell_size)) + 2
        nz = int(np.floor((hi_xz[1] - oz) / cell_size)) + 2
        return cls(float(ox), float(oz), float(cell_size), nx, nz)

    @property
    def num_columns(self) -> int:
        return self.nx * self.nz

    def cell_of(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ix = np.floor((np.asarray(x) - self.origin_x) / self.cell_size).astype(np.int64)
        iz = np.floor((np.asarray(z) - self.origin_z) / self.cell_size).astype(np.int64)
        return ix, iz

    def column_of(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Flat column ids of world (x, z); -1 outside the grid."""
        ix, iz = self.cell_of(x, z)
        inside = (ix >= 0) & (ix < self.nx) & (iz >= 0) & (iz < self.nz)
        return np.where(inside, ix * self.nz + iz, -1)

    def centre_xz(self, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ix, iz = np.divmod(np.asarray(col, dtype=np.int64), self.nz)
        return self.origin_x + (ix + 0.5) * self.cell_size, self.origin_z + (iz + 0.5) * self.cell_size


@dataclass
class Surfaces:
    """Walkable surfaces: one per (column, layer), sorted by (col, y).

    col: flat column id; y: floor height (top of the merged solid span); ceiling: bottom of the
    next span above (inf where nothing is above)."""

    grid: GridSpec
    col: np.ndarray  # int64 (S,)
    y: np.ndarray  # float64 (S,)
    ceiling: np.ndarray  # float64 (S,)


@dataclass
class SolidSpans:
    """Merged solid spans [bottom, top] per column, sorted by (col, bottom); disjoint in a column."""

    col: np.ndarray  # int64
    bottom: np.ndarray  # float64
    top: np.ndarray  # float64

    def overlaps(self, col: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Whether column `col` holds solid geometry within heights [lo, hi] (vectorised)."""
        n = len(self.col)
        if n == 0:
            return np.zeros(np.shape(col), dtype=bool)
        base = float(self.bottom.min()) - 1.0
        stride = float(self.top.max()) - base + 2.0
        key = self.col * stride + (self.top - base)
        # first span of the column whose top reaches lo; spans are disjoint so tops are sorted too
        j = np.searchsorted(key, col * stride + np.clip(lo - base, 0.0, stride - 1.0))
        jj = np.clip(j, 0, n - 1)
        return (j < n) & (self.col[jj] == col) & (self.bottom[jj] <= hi) & (col >= 0)


def rasterise_spans(tri: np.ndarray, grid: GridSpec, walkable_tri: np.ndarray):
    """All (column, ymin, ymax, walkable) spans of the triangles (T, 3, 3), one per
    triangle-column overlap. Returns col int64, ymin float64, ymax float64, walkable bool
    (unsorted)."""
    tri = np.ascontiguousarray(tri, dtype=np.float64)
    cs = grid.cell_size
    eps = 1e-6 * max(1.0, cs)
    tmin, tmax = tri.min(axis=1), tri.max(axis=1)
    ix0 = np.floor((tmin[:, 0] - eps - grid.origin_x) / cs).astype(np.int64)
    ix1 = np.floor((tmax[:, 0] + eps - grid.origin_x) / cs).astype(np.int64)
    iz0 = np.floor((tmin[:, 2] - eps - grid.origin_z) / cs).astype(np.int64)
    iz1 = np.floor((tmax[:, 2] + eps - grid.origin_z) / cs).astype(np.int64)
    counts = (ix1 - ix0 + 1) * (iz1 - iz0 + 1)
    ends = np.cumsum(counts)
    if len(ends) and ends[-1] > _MAX_PAIRS:
        raise ValueError(
            f"rasterising {len(tri)} triangles at cell_size {cs} needs {int(ends[-1])} triangle-cell tests "
            f"(> {_MAX_PAIRS}); the scene is too large for this cell size (crop it or raise cell_size)"
        )
    # chunks of whole triangles with about _PAIRS_PER_CHUNK candidate cells each (one huge
    # triangle may make a chunk of its own); outputs are sized by the candidate count
    cuts = np.searchsorted(ends, np.arange(_PAIRS_PER_CHUNK, ends[-1], _PAIRS_PER_CHUNK))
    bounds = np.unique(np.concatenate([[0], cuts, [len(tri)]]))
    out_col, out_lo, out_hi, out_walk = [], [], [], []
    chunks = list(zip(bounds[:-1], bounds[1:]))
    for t0, t1 in progress(chunks, desc="rasterise", total=len(chunks), disable=len(chunks) < 8):
        if t1 <= t0:
            continue
        size = int(counts[t0:t1].sum())
        col = np.empty(size, dtype=np.int64)
        lo, hi = np.empty(size), np.empty(size)
        which = np.empty(size, dtype=np.int64)
        n = _rasterise_kernel(
            tri[t0:t1], ix0[t0:t1], ix1[t0:t1], iz0[t0:t1], iz1[t0:t1],
            grid.origin_x, grid.origin_z, cs, eps, grid.nz, col, lo, hi, which,
        )
        out_col.append(col[:n])
        out_lo.append(lo[:n])
        out_hi.append(hi[:n])
        out_walk.append(walkable_tri[t0 + which[:n]])
    if not out_col:
        empty = np.zeros(0)
        return empty.astype(np.int64), empty, empty, empty.astype(bool)
    return np.concatenate(out_col), np.concatenate(out_lo), np.concatenate(out_hi), np.concatenate(out_walk)


@numba.njit(nogil=True, cache=True)
def _rasterise_kernel(tri, ix0, ix1, iz0, iz1, ox, oz, cs, eps, nz, out_col, out_lo, out_hi, out_tri):
    n = 0
    for t in range(tri.shape[0]):
        for ix in range(ix0[t], ix1[t] + 1):
            x0 = ox + ix * cs - eps
            for iz in range(iz0[t], iz1[t] + 1):
                z0 = oz + iz * cs - eps
                lo, hi = _y_range_in_cell(tri[t], x0, z0, x0 + cs + 2 * eps, z0 + cs + 2 * eps)
                if lo <= hi:
                    out_col[n] = ix * nz + iz
                    out_lo[n] = lo
                    out_hi[n] = hi
                    out_tri[n] = t
                    n += 1
    return n


@numba.njit(nogil=True, cache=True, inline="always")
def _y_range_in_cell(P, x0, z0, x1, z1):
    """Exact y-range of triangle P (3, 3) inside the column [x0, x1] x [z0, z1]; lo > hi if it
    misses. The clipped polygon's vertices are the triangle's vertices inside the square, the
    triangle's edge crossings of the square's sides, and the square's corners inside the
    triangle's XZ projection (lifted onto its plane)."""
    lo, hi = np.inf, -np.inf
    for k in range(3):
        x, y, z = P[k, 0], P[k, 1], P[k, 2]
        if x0 <= x <= x1 and z0 <= z <= z1:
            lo, hi = min(lo, y), max(hi, y)
    for k in range(3):
        px, py, pz = P[k, 0], P[k, 1], P[k, 2]
        qx, qy, qz = P[(k + 1) % 3, 0], P[(k + 1) % 3, 1], P[(k + 1) % 3, 2]
        dx, dy, dz = qx - px, qy - py, qz - pz
        if dx != 0.0:
            for plane in (x0, x1):
                s = (plane - px) / dx
                if 0.0 <= s <= 1.0:
                    u = pz + s * dz
                    if z0 <= u <= z1:
                        y = py + s * dy
                        lo, hi = min(lo, y), max(hi, y)
        if dz != 0.0:
            for plane in (z0, z1):
                s = (plane - pz) / dz
                if 0.0 <= s <= 1.0:
                    u = px + s * dx
                    if x0 <= u <= x1:
                        y = py + s * dy
                        lo, hi = min(lo, y), max(hi, y)
    ax, ay, az = P[0, 0], P[0, 1], P[0, 2]
    e1x, e1z = P[1, 0] - ax, P[1, 2] - az
    e2x, e2z = P[2, 0] - ax, P[2, 2] - az
    den = e1x * e2z - e2x * e1z
    scale = abs(e1x * e2z) + abs(e2x * e1z)
    if scale > 0.0 and abs(den) > 1e-9 * scale:  # not seen edge-on from above (walls are)
        ylo = min(ay, min(P[1, 1], P[2, 1]))
        yhi = max(ay, max(P[1, 1], P[2, 1]))
        for corner in range(4):
            cx = x0 if corner % 2 == 0 else x1
            cz = z0 if corner < 2 else z1
            rx, rz = cx - ax, cz - az
            w1 = (rx * e2z - e2x * rz) / den
            w2 = (e1x * rz - rx * e1z) / den
            w0 = 1.0 - w1 - w2
            if w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0:
                y = min(max(w0 * ay + w1 * P[1, 1] + w2 * P[2, 1], ylo), yhi)
                lo, hi = min(lo, y), max(hi, y)
    return lo, hi


@numba.njit(nogil=True, cache=True)
def column_y_range(tri: np.ndarray, x0: np.ndarray, z0: np.ndarray, w: float):
    """Exact y-range of each triangle (P, 3, 3) inside its square [x0, x0+w] x [z0, z0+w];
    lo > hi where it misses (the rasteriser's per-cell test, exposed for checking)."""
    lo, hi = np.empty(tri.shape[0]), np.empty(tri.shape[0])
    for i in range(tri.shape[0]):
        lo[i], hi[i] = _y_range_in_cell(tri[i], x0[i], z0[i], x0[i] + w, z0[i] + w)
    return lo, hi


def merge_spans(col, ymin, ymax, walk, max_climb: float):
    """Merge overlapping spans per column (Recast's rcAddSpan rule, vectorised).

    A merged span's top is walkable when a walkable triangle reaches within max_climb of it (so a
    floor with a low kerb or a stair riser stays walkable, a floor crossed by a wall does not).
    Returns merged col, bottom, top, walkable sorted by (col, bottom)."""
    if len(col) == 0:
        return col, ymin, ymax, walk
    ybase = float(ymin.min())
    height = float(ymax.max()) - ybase + 1.0
    # one float64 key (column-major, then bottom) sorts ~3x faster than a two-key lexsort; its
    # resolution (col * height * 2^-52, well under a micrometre) is far below _MERGE_GAP
    order = np.argsort(col * height + (ymin - ybase))
    col, ymin, ymax, walk = col[order], ymin[order], ymax[order], walk[order]
    # Segmented running max of span tops: offsetting each column by col*height makes one global
    # cumulative max restart at every column (columns are sorted and never overlap in key).
    key_top = col * height + (ymax - ybase)
    run_top = np.maximum.accumulate(key_top) - col * height + ybase
    new = np.ones(len(col), dtype=bool)
    new[1:] = (col[1:] != col[:-1]) | (ymin[1:] > run_top[:-1] + _MERGE_GAP)
    starts = np.flatnonzero(new)
    m_col, m_bottom = col[starts], ymin[starts]
    m_top = np.maximum.reduceat(ymax, starts)
    group = np.cumsum(new) - 1
    near_top = walk & (ymax >= m_top[group] - max_climb)
    m_walk = np.logical_or.reduceat(near_top, starts)
    # Low-hanging obstacles (Recast's rcFilterLowHangingWalkableObstacles): a non-walkable span
    # whose top is within a climb of the walkable span below can be stepped onto.
    same = m_col[1:] == m_col[:-1]
    step_on = same & m_walk[:-1] & ~m_walk[1:] & (m_top[1:] - m_top[:-1] <= max_climb)
    m_walk[1:] |= step_on
    return m_col, m_bottom, m_top, m_walk


def walkable_surfaces(
    vertices: np.ndarray,
    faces: np.ndarray,
    cell_size: float,
    agent_height: float,
    max_climb: float,
    max_slope_deg: float,
) -> tuple[Surfaces, SolidSpans]:
    """Rasterise a mesh (world frame, Y-up, metres): walkable span tops with headroom, and all
    merged solid spans (to tell walls from drops beside a surface)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"mesh faces index vertices outside 0..{len(vertices) - 1}")
    tri = vertices[faces]
    if not np.isfinite(tri).all():
        raise ValueError("mesh has non-finite vertex coordinates")
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normal, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(norm > 0, normal[:, 1] / norm, -1.0)
    walkable_tri = up >= np.cos(np.radians(max_slope_deg)) - 1e-9
    lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)  # referenced vertices only
    grid = GridSpec.covering(lo[[0, 2]], hi[[0, 2]], cell_size)
    if grid.num_columns > 2**31 - 1:
        raise ValueError(
            f"navigation grid of {grid.nx} x {grid.nz} columns at cell_size {cell_size} is too large "
            f"(scene extent {hi - lo} m); raise cell_size or crop the mesh"
        )
    col, ymin, ymax, walk = rasterise_spans(tri, grid, walkable_tri)
    m_col, m_bottom, m_top, m_walk = merge_spans(col, ymin, ymax, walk, max_climb)
    ceiling = np.full(len(m_col), np.inf)
    same = m_col[1:] == m_col[:-1]
    ceiling[:-1][same] = m_bottom[1:][same]
    keep = m_walk & (ceiling - m_top >= agent_height)
    log.debug("height field: %d spans -> %d merged -> %d walkable surfaces", len(col), len(m_col), int(keep.sum()))
    return Surfaces(grid, m_col[keep], m_top[keep], ceiling[keep]), SolidSpans(m_col, m_bottom, m_top)
