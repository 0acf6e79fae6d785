"""Navigation for the builtin simulator: where an agent can stand and how it walks. Torch-free.

`NavGrid.from_mesh(mesh, nav)` turns a scene mesh (world frame, Y-up, metres) into a graph of
walkable cells, following habitat-sim's NavMeshSettings (agent_height, agent_radius,
agent_max_climb, agent_max_slope, cell_size, cell_height):

1. `datagen.sim.heightfield` rasterises every triangle into the columns of a cell_size XZ grid
   (Recast's voxelisation; vertical rays would miss wall sheets): walkable surfaces are tops of solid spans reached by a
   triangle no steeper than agent_max_slope with agent_height of free space above. A column can
   hold several surfaces (floors above each other, a table top over the floor).
2. Each surface links to the surface in each of its 8 neighbour columns whose height differs by
   at most agent_max_climb, with agent_height of headroom over both (how stairs join floors);
   a diagonal link also needs both orthogonal links (no corner cutting).
3. Erosion by agent_radius: surfaces closer than the radius (graph distance over the surface, so
   it follows stairs) to an obstacle or a drop are dropped. Distances use
   `scipy.sparse.csgraph.dijkstra` from all border cells at once.
4. Islands are connected components (`scipy.sparse.csgraph.connected_components`), numbered by
   area, largest first. Unroofed islands (a box ceiling's top face, ground outside the building)
   are dropped when some island is roofed, unless `keep_unroofed=True`.
5. Geodesics: Dijkstra over the 8-connected graph with 3D edge lengths gives the cell path;
   a line-of-sight pass then shortens it, accepting a shortcut only when every cell the straight
   segment crosses (checked at quarter-cell steps, diagonal steps need both orthogonal cells) is
   navigable within half a climb of the segment's interpolated height and consecutive cells are
   linked, so the path stays on walkable cells, follows the surface and clears walls.
   `geodesic_distance` is the length of that polyline, so the two always agree.

Floors (`floor_heights`) are the heights of the largest flat navigable areas at least
agent_height apart (datagen.sim.floors, the rule every backend uses). Accuracy: the navigable
boundary is within half a cell of the radius-inflated obstacles. Speed (2-core box, shared): a 1.7 M-triangle two-floor house at cell_size 0.05 builds
in ~12 s and ~1 GB; a geodesic query is a Dijkstra from the start cell (cached per start) plus
the shortening, tens of milliseconds. Must not import torch (or anything beyond numpy, scipy,
numba and trimesh at the boundary).
"""
from __future__ import annotations

import json
import logging
import time
import zipfile
from collections import OrderedDict
from dataclasses import asdict
from pathlib import Path
from typing import Optional

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from slamformer.core.io import atomic_path

from .base import NavSettings
from .floors import floor_index as _floor_index
from .floors import floor_levels
from .heightfield import GridSpec, SolidSpans, Surfaces, walkable_surfaces

log = logging.getLogger(__name__)

FORMAT = "slamformer-navgrid-v1"
# 8 neighbour directions (dx, dz): 4 orthogonal first, then diagonals.
_DIRS = np.array([(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)], dtype=np.int64)
_OPPOSITE = np.array([1, 0, 3, 2, 7, 6, 5, 4])
# direction index of a column step (dx, dz), indexed [(dx + 1) * 3 + (dz + 1)]; -1 for (0, 0)
_DIR_OF_STEP = np.full(9, -1, dtype=np.int64)
for _d, (_dx, _dz) in enumerate(_DIRS):
    _DIR_OF_STEP[(_dx + 1) * 3 + (_dz + 1)] = _d
# diagonal direction d (4..7) -> the orthogonal directions of its x step and its z step
_DIAG_ORTHO = {_d: (int(_DIR_OF_STEP[(_DIRS[_d, 0] + 1) * 3 + 1]), int(_DIR_OF_STEP[3 + _DIRS[_d, 1] + 1]))
               for _d in range(4, 8)}
_SSSP_CACHE = 8  # single-source results kept (trajectories query many goals from one start)


class _Lookup:
    """Find, for query points, the surface in their column nearest in height (vectorised)."""

    def __init__(self, grid: GridSpec, col: np.ndarray, y: np.ndarray, margin: float):
        self.grid, self.col, self.y = grid, col, y
        self.ybase = float(y.min()) - margin if len(y) else 0.0
        # column stride larger than the height range plus any query offset: keys never interleave
        self.stride = (float(y.max()) - self.ybase + 2 * margin + 1.0) if len(y) else 1.0
        self.key = col * self.stride + (y - self.ybase)

    def query_key(self, col: np.ndarray, y: np.ndarray) -> np.ndarray:
        return col * self.stride + (np.clip(y - self.ybase, -0.5, self.stride - 0.5))

    def nearest(self, col: np.ndarray, y: np.ndarray, tol: float) -> np.ndarray:
        """Index of the surface in column `col` nearest to height y within tol; -1 if none."""
        col, y = np.asarray(col, np.int64), np.asarray(y, np.float64)
        n = len(self.col)
        if n == 0:
            return np.full(col.shape, -1, dtype=np.int64)
        idx = np.searchsorted(self.key, self.query_key(col, y))
        best = np.full(col.shape, -1, dtype=np.int64)
        best_dy = np.full(col.shape, np.inf)
        for j in (idx - 1, idx):
            jj = np.clip(j, 0, n - 1)
            dy = np.abs(self.y[jj] - y)
            ok = (j >= 0) & (j < n) & (self.col[jj] == col) & (col >= 0) & (dy <= tol) & (dy < best_dy)
            best = np.where(ok, jj, best)
            best_dy = np.where(ok, dy, best_dy)
        return best

    def highest_below(self, col: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Index of the highest surface in column `col` at or below height y; -1 if none."""
        n = len(self.col)
        if n == 0:
            return np.full(np.shape(col), -1, dtype=np.int64)
        j = np.searchsorted(self.key, self.query_key(col, y), side="right") - 1
        jj = np.clip(j, 0, n - 1)
        ok = (j >= 0) & (self.col[jj] == col) & (col >= 0) & (self.y[jj] <= y)
        return np.where(ok, jj, -1)


def _links(grid: GridSpec, col, y, ceiling, max_climb: float, agent_height: float) -> np.ndarray:
    """(S, 8) neighbour surface per direction (-1 where none): height step <= max_climb and
    agent_height of headroom over both; diagonals also need both orthogonal links."""
    S = len(col)
    nb = np.full((S, 8), -1, dtype=np.int64)
    if S == 0:
        return nb.astype(np.int32)
    look = _Lookup(grid, col, y, margin=max_climb)
    ix, iz = np.divmod(col, grid.nz)

    def headroom_ok(i, j):
        return np.minimum(ceiling[i], ceiling[j]) - np.maximum(y[i], y[j]) >= agent_height

    idx_all = np.arange(S)
    for d in range(4):
        dx, dz = _DIRS[d]
        jx, jz = ix + dx, iz + dz
        inside = (jx >= 0) & (jx < grid.nx) & (jz >= 0) & (jz < grid.nz)
        ncol = jx * grid.nz + jz
        start = np.searchsorted(look.key, look.query_key(ncol, y - max_climb))
        best = np.full(S, -1, dtype=np.int64)
        # With agent_height > 2 * max_climb at most one surface of a column can qualify; look at
        # a few in case of tall climbs.
        for k in range(3):
            j = start + k
            jj = np.clip(j, 0, S - 1)
            ok = inside & (best < 0) & (j < S) & (col[jj] == ncol) & (y[jj] <= y + max_climb) & (y[jj] >= y - max_climb)
            ok &= headroom_ok(idx_all, jj)
            best = np.where(ok, jj, best)
        nb[:, d] = best
    # keep only mutual links, so the graph is symmetric whatever the column contents
    for d in range(4):
        j = nb[:, d]
        back = np.where(j >= 0, nb[np.clip(j, 0, S - 1), _OPPOSITE[d]], -1)
        nb[:, d] = np.where(back == idx_all, j, -1)
    for d in range(4, 8):
        ex, ez = _DIAG_ORTHO[d]
        b, c = nb[:, ex], nb[:, ez]
        via_b = np.where(b >= 0, nb[np.clip(b, 0, S - 1), ez], -1)
        via_c = np.where(c >= 0, nb[np.clip(c, 0, S - 1), ex], -1)
        t = np.clip(via_b, 0, S - 1)
        ok = (via_b >= 0) & (via_b == via_c) & (np.abs(y[t] - y) <= max_climb) & headroom_ok(idx_all, t)
        nb[:, d] = np.where(ok, via_b, -1)
    return nb.astype(np.int32)


def _graph(grid: GridSpec, nb: np.ndarray, y: np.ndarray, horizontal_only: bool = False) -> csr_matrix:
    """Sparse symmetric adjacency with edge lengths (3D, or horizontal only)."""
    S = len(nb)
    rows = np.repeat(np.arange(S), 8).reshape(S, 8)
    step = np.hypot(_DIRS[:, 0], _DIRS[:, 1]) * grid.cell_size
    valid = nb >= 0
    r, c = rows[valid], nb[valid].astype(np.int64)
    horiz = np.broadcast_to(step, nb.shape)[valid]
    w = horiz if horizontal_only else np.hypot(horiz, y[c] - y[r])
    return csr_matrix((w, (r, c)), shape=(S, S))


def _restricted_links(nb: np.ndarray, keep: np.ndarray, surfaces: Surfaces, nav: NavSettings) -> np.ndarray:
    """Links among the kept surfaces, renumbered: the full links minus those to dropped cells,
    and minus diagonals whose orthogonal cells were dropped. This equals recomputing `_links` on
    the subset when agent_height > 2 * max_climb (then a column has at most one candidate per
    link); otherwise it recomputes."""
    sel = np.flatnonzero(keep)
    if nav.agent_height <= 2 * nav.agent_max_climb:
        return _links(
            surfaces.grid, surfaces.col[sel], surfaces.y[sel], surfaces.ceiling[sel],
            nav.agent_max_climb, nav.agent_height,
        )
    renumber = np.full(len(keep), -1, dtype=np.int64)
    renumber[sel] = np.arange(len(sel))
    sub = nb[sel].astype(np.int64)
    out = np.where(sub >= 0, renumber[np.clip(sub, 0, None)], -1)
    for d in range(4, 8):
        ex, ez = _DIAG_ORTHO[d]
        out[:, d] = np.where((out[:, ex] >= 0) & (out[:, ez] >= 0), out[:, d], -1)
    return out.astype(np.int32)


def _eroded(surfaces: Surfaces, solid: SolidSpans, nb: np.ndarray, nav: NavSettings) -> np.ndarray:
    """Mask of surfaces at least agent_radius from an obstacle or a drop.

    A surface with a missing link borders either an obstacle (the neighbour column holds solid
    geometry at the agent's level: a wall, a box, a low ceiling, a high riser) or a drop (the
    neighbour column is free there: a ledge, the mesh's end). The conservative rasterisation
    puts an obstacle anywhere in the neighbour cell and a ledge's edge anywhere in the border
    cell itself, so the distance to the boundary is taken from the neighbour cell's centre or
    the border cell's own centre: exact to half a cell either way, without bias. Distances run
    over the walkable graph (so they follow stairs) from a virtual source joined to every border
    surface by its offset, with `scipy.sparse.csgraph.dijkstra`; the graph (octile) distance
    over-estimates the Euclidean one by at most 8%, a few millimetres for typical radii."""
    grid, y = surfaces.grid, surfaces.y
    S = len(nb)
    radius = nav.agent_radius
    if radius <= 0 or S == 0:
        return np.ones(S, dtype=bool)
    missing = nb < 0
    s_idx, d_idx = np.nonzero(missing)
    if len(s_idx) == 0:
        return np.ones(S, dtype=bool)
    ix, iz = np.divmod(surfaces.col[s_idx], grid.nz)
    jx, jz = ix + _DIRS[d_idx, 0], iz + _DIRS[d_idx, 1]
    inside = (jx >= 0) & (jx < grid.nx) & (jz >= 0) & (jz < grid.nz)
    ncol = np.where(inside, jx * grid.nz + jz, -1)
    ys = y[s_idx]
    obstacle = solid.overlaps(ncol, ys - nav.agent_max_climb, ys + nav.agent_height)
    step = np.hypot(_DIRS[d_idx, 0], _DIRS[d_idx, 1]) * grid.cell_size
    offset = np.full(S, np.inf)
    # 1e-9 rather than 0: csgraph would drop an explicit zero-weight edge
    np.minimum.at(offset, s_idx, np.where(obstacle, step, 1e-9))
    border = np.flatnonzero(np.isfinite(offset))
    g = _graph(grid, nb, y, horizontal_only=True).tocoo()
    rows = np.concatenate([g.row, np.full(len(border), S)])
    cols = np.concatenate([g.col, border])
    w = np.concatenate([g.data, offset[border]])
    g = csr_matrix((w, (rows, cols)), shape=(S + 1, S + 1))
    dist = dijkstra(g, directed=True, indices=S, limit=radius + grid.cell_size)[:S]
    return dist >= radius - 1e-6


class NavGrid:
    """Walkable cells of one scene and geodesic queries on them (see the module docstring).

    Points are world-frame (x, y, z) with y up; floor points have y on the walkable surface.
    A point is navigable when its column holds a navigable cell within `y_tolerance` of its
    height (max(cell_height, agent_max_climb): a point on a stair may sit a step below or above
    the cell it is over).

    Build: `from_mesh(mesh, nav)`, `load(path)`; `save(path)`. Points: `sample_navigable`,
    `snap`, `is_navigable`, `floor_height`. Paths: `shortest_path`, `geodesic_distance`,
    `grid_distance`. Structure: `num_floors`, `floor_heights`, `num_islands`,
    `island_index(p)`, `island_area(i)` (island 0 is the largest), `navigable_area`, `stats()`,
    `top_down_image()`. Arrays: `positions` (N, 3) navigable cell centres on the floor,
    `island` (N,), `neighbours` (N, 8) linked cells (-1 none)."""

    def __init__(
        self,
        nav: NavSettings,
        surfaces: Surfaces,
        nav_mask: np.ndarray,
        build_info: Optional[dict] = None,
        neighbours: Optional[np.ndarray] = None,
    ):
        """From walkable `surfaces` and the mask of navigable ones; `neighbours` (N, 8) are their
        links when already known (computed otherwise)."""
        self.nav = nav
        self.grid = surfaces.grid
        self.surfaces = surfaces
        self.nav_mask = np.asarray(nav_mask, dtype=bool)
        self.build_info = dict(build_info or {})
        self.y_tolerance = max(nav.cell_height, nav.agent_max_climb)
        # A shortcut may pass at most half a climb above or below the cells it crosses, so paths
        # follow the surface (up and over a kerb, not through it; along stairs within half a riser).
        self._pull_tolerance = 0.5 * nav.agent_max_climb + 1e-6
        sel = np.flatnonzero(self.nav_mask)
        self.col, self.y, self.ceiling = surfaces.col[sel], surfaces.y[sel], surfaces.ceiling[sel]
        if neighbours is None:
            neighbours = _links(self.grid, self.col, self.y, self.ceiling, nav.agent_max_climb, nav.agent_height)
        self.neighbours = np.asarray(neighbours, dtype=np.int32)
        if self.neighbours.shape != (len(sel), 8):
            raise ValueError(f"neighbours must be ({len(sel)}, 8), got {self.neighbours.shape}")
        self._graph = _graph(self.grid, self.neighbours, self.y)
        n_isl, labels = connected_components(self._graph, directed=False) if len(sel) else (0, np.zeros(0, np.int64))
        # number islands by area, largest first (habitat's island indices are arbitrary; ours are useful)
        sizes = np.bincount(labels, minlength=n_isl)
        rank = np.empty(n_isl, dtype=np.int64)
        rank[np.argsort(-sizes, kind="stable")] = np.arange(n_isl)
        self.island = rank[labels] if len(sel) else labels
        self._island_cells = np.sort(sizes)[::-1]
        self._lookup = _Lookup(self.grid, self.col, self.y, margin=self.y_tolerance)
        self._surface_lookup = _Lookup(
            self.grid, surfaces.col, surfaces.y, margin=nav.agent_max_climb + self.y_tolerance
        )
        cx, cz = self.grid.centre_xz(self.col)
        self.positions = np.stack([cx, self.y, cz], axis=1) if len(sel) else np.zeros((0, 3))
        self.floor_heights = floor_levels(self.y, self.cell_area, nav.agent_height)
        self._kdtree = None
        self._sssp: OrderedDict = OrderedDict()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_mesh(cls, mesh, nav: NavSettings, *, keep_unroofed: bool = False) -> "NavGrid":
        """Build from a trimesh.Trimesh (or Scene) in the world frame (Y-up, metres).

        keep_unroofed: keep islands with mostly nothing above them even when a roofed island
        exists (by default they are the top of a ceiling box or ground outside the building)."""
        import trimesh  # the mesh type at this boundary; imported here so queries need only numpy

        if isinstance(mesh, trimesh.Scene):
            mesh = mesh.to_geometry()
        faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))))
        if len(faces) == 0:
            raise ValueError("NavGrid.from_mesh: the mesh has no triangles")
        _check_settings(nav)
        t0 = time.perf_counter()
        surfaces, solid = walkable_surfaces(
            mesh.vertices, faces, nav.cell_size, nav.agent_height, nav.agent_max_climb, nav.agent_max_slope
        )
        t1 = time.perf_counter()
        nb = _links(surfaces.grid, surfaces.col, surfaces.y, surfaces.ceiling, nav.agent_max_climb, nav.agent_height)
        keep = _eroded(surfaces, solid, nb, nav)
        t2 = time.perf_counter()
        if not keep_unroofed and keep.any():
            keep = _drop_unroofed_islands(nav, surfaces, keep, nb)
        info = {
            "triangles": int(len(faces)),
            "rasterise_s": round(t1 - t0, 3),
            "erode_s": round(t2 - t1, 3),
        }
        grid = cls(nav, surfaces, keep, info, neighbours=_restricted_links(nb, keep, surfaces, nav))
        grid.build_info["total_s"] = round(time.perf_counter() - t0, 3)
        if grid.num_cells == 0:
            log.warning("navigation grid: no navigable cell in a mesh of %d triangles (settings %s)", len(faces), nav)
        log.info(
            "navigation grid: %d triangles -> %d navigable cells (%.1f m^2), %d island(s), floors %s in %.1f s",
            len(faces), grid.num_cells, grid.navigable_area, grid.num_islands,
            np.round(grid.floor_heights, 2).tolist(), grid.build_info["total_s"],
        )
        return grid

    def save(self, path) -> None:
        """Write an .npz cache (atomically): settings, grid, surfaces, navigable mask and links."""
        g = self.grid
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(
                    f,
                    format=np.array(FORMAT),
                    nav=np.array(json.dumps(asdict(self.nav))),
                    build_info=np.array(json.dumps(self.build_info)),
                    grid=np.array([g.origin_x, g.origin_z, g.cell_size, g.nx, g.nz], dtype=np.float64),
                    surface_col=self.surfaces.col,
                    surface_y=self.surfaces.y,
                    surface_ceiling=self.surfaces.ceiling,
                    nav_mask=self.nav_mask,
                    neighbours=self.neighbours,
                )

    @classmethod
    def load(cls, path, nav: Optional[NavSettings] = None) -> "NavGrid":
        """Read a cache written by `save`. With `nav`, the cache must have been built with it."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path}: unreadable navigation grid cache ({exc})") from exc
        fmt = str(arrays.get("format", "none"))
        if fmt != FORMAT:
            raise ValueError(f"{path}: not a navigation grid cache (format '{fmt}', expected '{FORMAT}')")
        try:
            stored = NavSettings(**json.loads(str(arrays["nav"])))
            ox, oz, cs, nx, nz = arrays["grid"]
            grid = GridSpec(float(ox), float(oz), float(cs), int(nx), int(nz))
            surfaces = Surfaces(
                grid, arrays["surface_col"].astype(np.int64), arrays["surface_y"], arrays["surface_ceiling"]
            )
            mask, info = arrays["nav_mask"].astype(bool), json.loads(str(arrays["build_info"]))
            neighbours = arrays["neighbours"]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: corrupt navigation grid cache ({exc!r})") from exc
        if nav is not None and nav != stored:
            raise ValueError(f"{path}: cache was built with {stored}, not {nav}")
        n = int(mask.sum())
        if (
            len(mask) != len(surfaces.col)
            or neighbours.shape != (n, 8)
            or (len(neighbours) and (neighbours.min() < -1 or neighbours.max() >= n))
        ):
            raise ValueError(f"{path}: corrupt navigation grid cache (surfaces, mask and links disagree)")
        return cls(stored, surfaces, mask, info, neighbours=neighbours)

    # ------------------------------------------------------------------ summary
    @property
    def cell_area(self) -> float:
        return self.grid.cell_size**2

    @property
    def num_cells(self) -> int:
        return len(self.col)

    @property
    def navigable_area(self) -> float:
        """Horizontal navigable area in m^2."""
        return self.num_cells * self.cell_area

    @property
    def num_islands(self) -> int:
        return len(self._island_cells)

    @property
    def largest_island_index(self) -> int:
        return 0 if self.num_islands else -1

    def island_area(self, island_index: int = -1) -> float:
        """Area in m^2 of one island, or of all (-1)."""
        if island_index < 0:
            return self.navigable_area
        return float(self._island_cells[island_index]) * self.cell_area

    def island_index(self, point) -> int:
        """Island of the navigable cell at (or nearest to) `point`; -1 if the grid is empty."""
        node = self._snap_node(np.asarray(point, np.float64))[1]
        return int(self.island[node]) if node >= 0 else -1

    @property
    def num_floors(self) -> int:
        return len(self.floor_heights)

    def stats(self) -> dict:
        return {
            "navigable_cells": self.num_cells,
            "navigable_area_m2": round(self.navigable_area, 3),
            "num_islands": self.num_islands,
            "largest_island_area_m2": round(self.island_area(0), 3) if self.num_islands else 0.0,
            "floor_heights": [round(float(h), 3) for h in self.floor_heights],
            **self.build_info,
        }

    # ------------------------------------------------------------------ point queries
    def _node_at(self, points: np.ndarray, tol: Optional[float] = None) -> np.ndarray:
        points = np.atleast_2d(points)
        col = self.grid.column_of(points[:, 0], points[:, 2])
        return self._lookup.nearest(col, points[:, 1], self.y_tolerance if tol is None else tol)

    def is_navigable(self, point, max_y_delta: Optional[float] = None) -> bool:
        """Whether `point` is over a navigable cell within max_y_delta (default y_tolerance) of its floor."""
        p = _as_point(point)
        return bool(self._node_at(p[None], max_y_delta)[0] >= 0)

    def _snap_node(self, p: np.ndarray) -> tuple[np.ndarray, int]:
        node = int(self._node_at(p[None])[0])
        if node >= 0:  # on a navigable cell: keep x, z, put it on the floor
            return np.array([p[0], self.y[node], p[2]]), node
        if self.num_cells == 0:
            return np.full(3, np.nan), -1
        if self._kdtree is None:
            from scipy.spatial import cKDTree

            self._kdtree = cKDTree(self.positions)
        node = int(self._kdtree.query(p)[1])
        return self.positions[node].copy(), node

    def snap(self, point) -> np.ndarray:
        """Nearest navigable floor point (3,): the point itself put on the floor when it is over a
        navigable cell, else the centre of the nearest navigable cell (3D distance); NaNs if the
        scene has no navigable cell."""
        return self._snap_node(_as_point(point))[0]

    def floor_height(self, point) -> float:
        """Height of the walkable floor under `point`: the highest walkable surface of its column
        at or below point.y + agent_max_climb (walkable before erosion, so it works next to
        walls); where its column has none, the height of the snapped point."""
        p = _as_point(point)
        col = self.grid.column_of(p[0:1], p[2:3])
        j = int(self._surface_lookup.highest_below(col, p[1:2] + self.nav.agent_max_climb)[0])
        if j >= 0:
            return float(self.surfaces.y[j])
        return float(self.snap(p)[1])

    def sample_navigable(self, n: int, rng: np.random.Generator, island_index: int = -1) -> np.ndarray:
        """(n, 3) floor points uniformly over the navigable area (of one island, or all with -1)."""
        cells = np.arange(self.num_cells) if island_index < 0 else np.flatnonzero(self.island == island_index)
        if len(cells) == 0:
            raise ValueError(f"no navigable cells to sample (island_index={island_index}, {self.num_islands} islands)")
        pick = cells[rng.integers(0, len(cells), size=n)]
        jitter = rng.uniform(-0.5, 0.5, size=(n, 2)) * self.grid.cell_size
        pts = self.positions[pick].copy()
        pts[:, 0] += jitter[:, 0]
        pts[:, 2] += jitter[:, 1]
        return pts

    # ------------------------------------------------------------------ geodesics
    def _single_source(self, node: int) -> tuple[np.ndarray, np.ndarray]:
        hit = self._sssp.get(node)
        if hit is not None:
            self._sssp.move_to_end(node)
            return hit
        dist, pred = dijkstra(self._graph, directed=True, indices=node, return_predecessors=True)
        self._sssp[node] = (dist, pred)
        if len(self._sssp) > _SSSP_CACHE:
            self._sssp.popitem(last=False)
        return dist, pred

    def grid_distance(self, a, b) -> float:
        """Length of the 8-connected cell path between the cells of a and b (no shortening); inf
        if unreachable. Cheaper than geodesic_distance for filtering many pairs from one start."""
        _, na = self._snap_node(_as_point(a))
        _, nb = self._snap_node(_as_point(b))
        if na < 0 or nb < 0 or self.island[na] != self.island[nb]:
            return float("inf")
        return float(self._single_source(na)[0][nb])

    def shortest_path(self, a, b) -> np.ndarray:
        """(M, 3) waypoints from snap(a) to snap(b), M >= 2; (0, 3) when b is unreachable.

        Every waypoint is navigable and every straight segment between consecutive waypoints
        crosses only navigable, linked cells at its interpolated height."""
        sa, na = self._snap_node(_as_point(a))
        sb, nb = self._snap_node(_as_point(b))
        if na < 0 or nb < 0 or self.island[na] != self.island[nb]:
            return np.zeros((0, 3))
        if na == nb:
            return np.stack([sa, sb])
        dist, pred = self._single_source(na)
        if not np.isfinite(dist[nb]):
            return np.zeros((0, 3))
        chain = [nb]
        while chain[-1] != na:
            chain.append(int(pred[chain[-1]]))
        chain.reverse()
        nodes = np.array([na] + chain + [nb])
        points = np.concatenate([sa[None], self.positions[chain], sb[None]])
        keep = self._string_pull(points, nodes)
        path = points[keep]
        # drop zero-length steps (a snapped point at its cell centre), keeping both ends
        step = np.linalg.norm(np.diff(path, axis=0), axis=1)
        distinct = np.concatenate([[True], step[:-1] > 1e-12, [True]]) if len(path) > 2 else np.ones(len(path), bool)
        return path[distinct]

    def geodesic_distance(self, a, b) -> float:
        """Length of `shortest_path(a, b)` in metres; inf when unreachable."""
        path = self.shortest_path(a, b)
        if len(path) == 0:
            return float("inf")
        return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())

    def _segment_clear(self, p: np.ndarray, q: np.ndarray, node_p: int, node_q: int) -> bool:
        """Whether the straight segment p->q stays on navigable, linked cells near its height."""
        cs = self.grid.cell_size
        n = max(2, int(np.ceil(np.hypot(q[0] - p[0], q[2] - p[2]) / (0.25 * cs))) + 1)
        s = np.linspace(0.0, 1.0, n)[:, None]
        pts = p + s * (q - p)
        nodes = self._node_at(pts, self._pull_tolerance)
        if nodes[0] != node_p or nodes[-1] != node_q or (nodes < 0).any():
            return False
        change = np.flatnonzero(nodes[1:] != nodes[:-1])
        if len(change) == 0:
            return True
        u, v = nodes[change], nodes[change + 1]
        du, dv = np.divmod(self.col[u], self.grid.nz), np.divmod(self.col[v], self.grid.nz)
        dx, dz = dv[0] - du[0], dv[1] - du[1]
        if (np.abs(dx) > 1).any() or (np.abs(dz) > 1).any():
            return False
        d = _DIR_OF_STEP[(dx + 1) * 3 + (dz + 1)]
        if (d < 0).any():  # same column, other layer
            return False
        return bool((self.neighbours[u, d] == v).all())

    def _string_pull(self, points: np.ndarray, nodes: np.ndarray) -> list[int]:
        """Indices of the waypoints kept by greedy line-of-sight shortening.

        From each kept waypoint, jump to the farthest later one that is visible (doubling, then
        bisection); consecutive waypoints are always visible (same or linked cells)."""
        last = len(points) - 1
        keep, i = [0], 0
        while i < last:
            lo, hi, step = i + 1, None, 2
            while lo < last:
                j = min(i + step, last)
                if self._segment_clear(points[i], points[j], nodes[i], nodes[j]):
                    lo = j
                    step *= 2
                else:
                    hi = j
                    break
            if hi is not None:
                while hi - lo > 1:
                    mid = (lo + hi) // 2
                    if self._segment_clear(points[i], points[mid], nodes[i], nodes[mid]):
                        lo = mid
                    else:
                        hi = mid
            keep.append(lo)
            i = lo
        return keep

    # ------------------------------------------------------------------ previews
    def top_down_image(self, floor_index: Optional[int] = None) -> np.ndarray:
        """uint8 (nz, nx) map, row = z cell, column = x cell: 255 navigable, 128 walkable but
        within the agent radius of an obstacle or on a dropped island, 0 elsewhere. With
        floor_index, only surfaces assigned to that floor level (datagen.sim.floors.floor_index)."""
        img = np.zeros((self.grid.nz, self.grid.nx), dtype=np.uint8)
        s = self.surfaces
        sel = np.ones(len(s.col), dtype=bool)
        if floor_index is not None and self.num_floors:
            sel = _floor_index(s.y, self.floor_heights) == floor_index
        ix, iz = np.divmod(s.col, self.grid.nz)
        walk = sel & ~self.nav_mask
        img[iz[walk], ix[walk]] = 128
        navi = sel & self.nav_mask
        img[iz[navi], ix[navi]] = 255  # a navigable layer wins over a walkable one in the same column
        return img


def _as_point(point) -> np.ndarray:
    p = np.asarray(point, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.isfinite(p).all():
        raise ValueError(f"expected a finite 3D point (x, y, z), got {point!r}")
    return p


def _check_settings(nav: NavSettings) -> None:
    for name in ("agent_height", "cell_size", "cell_height"):
        if not getattr(nav, name) > 0:
            raise ValueError(f"navigation setting {name} must be > 0, got {getattr(nav, name)}")
    for name in ("agent_radius", "agent_max_climb"):
        if getattr(nav, name) < 0:
            raise ValueError(f"navigation setting {name} must be >= 0, got {getattr(nav, name)}")
    if not 0 <= nav.agent_max_slope < 90:
        raise ValueError(f"navigation setting agent_max_slope must be in [0, 90) degrees, got {nav.agent_max_slope}")


def _drop_unroofed_islands(nav: NavSettings, surfaces: Surfaces, keep: np.ndarray, nb_all: np.ndarray) -> np.ndarray:
    """Drop islands mostly open to the sky when at least one island is mostly roofed."""
    sel = np.flatnonzero(keep)
    nb = _restricted_links(nb_all, keep, surfaces, nav)
    n, labels = connected_components(_graph(surfaces.grid, nb, surfaces.y[sel]), directed=False)
    roofed = np.isfinite(surfaces.ceiling[sel])
    frac = np.bincount(labels, weights=roofed, minlength=n) / np.bincount(labels, minlength=n)
    if not (frac >= 0.5).any():
        return keep
    out = keep.copy()
    out[sel[frac[labels] < 0.5]] = False
    dropped = int((frac < 0.5).sum())
    if dropped:
        log.debug("dropped %d unroofed island(s) (%d cells)", dropped, int((frac[labels] < 0.5).sum()))
    return out
