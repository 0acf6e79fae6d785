"""Procedural multi-room scenes written like HM3D scenes.

`generate(seed, out_dir, preset=..., **params)` plans a layout (`layout.py`), meshes it into
per-object triangle meshes (each room's floor, walls and ceiling, door frames, stairs, furniture),
textures every surface with a procedural image (`textures.py`), bakes lighting into the vertices
(`lighting.py`; parameter `lighting`, default true), and writes `out_dir/<scene_id>/`:
  <scene_id>.glb           textured mesh (glTF Y-up, metres; one node per annotated object;
                           UVs are metres / TEXTURE_TILE_M with the default REPEAT sampler, so
                           readers must wrap UVs); with lighting, every primitive also carries
                           COLOR_0, the baked light (ambient occlusion plus ceiling lights with
                           soft shadows) that multiplies the texture (255 = texture as it is)
  <scene_id>.semantic.glb  the same geometry, vertex-coloured with each object's unique colour
  <scene_id>.semantic.txt  HM3D format: header, then `id,HEXCOLOR,"category",region_id`
  <scene_id>.rooms.json    rooms (region id, name, type, floor, boxes), doors, stairs, floors,
                           windows (span, sill and top heights, the backdrop's box)
  preview.png              top-down plan per floor
and returns the `SceneDescription` that the HM3D reader returns for scanned scenes.
With lighting the rectangles are meshed as grids (ROOM_GRID, PIECE_GRID: vertices where light
changes, near edges and corners) under TRIANGLE_BUDGET triangles; `lighting: false` gives
unlit scenes as generator version 1 made them (two triangles per rectangle, no COLOR_0).
Exterior walls get windows (parameter `windows`, default true): an opening from the sill to the
top with a closed outdoor backdrop behind it (plan_windows, WINDOW_*), so views out end at a
finite, exact depth and the backdrop's floor is no navigable area (too low to stand in).
Same seed and params give byte-identical files. Torch-free.
"""
from __future__ import annotations

import copy
import io
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import trimesh
from PIL import Image

from slamformer.core.io import atomic_path, atomic_write_bytes, atomic_write_text
from .base import SceneDescription
from .layout import (PRESET_DEFAULTS, PRESETS, WALL_T, Layout, place_furniture, plan_layout,
                     room_graph_longest_route)
from .lighting import LightingParams, bake_vertex_light, ceiling_lights, grid_lines, tone_map
from .textures import TEXTURE_SIZE, TEXTURE_TILE_M, make_texture

log = logging.getLogger(__name__)

SEMANTIC_HEADER = "HM3D Semantic Annotations"
GENERATOR_VERSION = "3"  # 2: baked lighting (COLOR_0), subdivided surfaces, indexed meshes; 3: windows

_FLOOR_KIND = {"bathroom": ["tiles"], "kitchen": ["tiles", "wood"], "hallway": ["tiles", "wood"],
               "staircase": ["wood", "tiles"], "landing": ["wood", "tiles"], "storage room": ["tiles", "plaster"]}
_WALL_KIND = {"bathroom": ["tiles", "plaster"], "kitchen": ["tiles", "plaster", "wallpaper_stripes"],
              "storage room": ["brick", "plaster"]}
_DEFAULT_FLOOR = ["wood", "carpet", "tiles"]
_DEFAULT_WALL = ["wallpaper_stripes", "wallpaper_damask", "plaster", "brick"]


class SceneGenerationError(RuntimeError):
    """Invalid preset/parameters, or a layout that cannot meet its guarantees."""


# ---------------------------------------------------------------- mesh pieces
# Where vertices go (lighting on): surfaces of rooms get grid lines 0.2 m in from each edge
# (ambient occlusion in corners and at the floor line) and at most 0.9 m apart in the middle;
# furniture, door frames and stairs a grid at most 0.6 m apart. Faces nobody sees (the bottom of a
# box standing on the floor, the hidden boards inside a closed box) and every rectangle with
# lighting off stay two triangles. These spacings keep the largest presets near 10k triangles,
# half the builtin renderer's rasteriser limit (datagen.sim.raycast.RASTER_MAX_FACES).
ROOM_GRID = {"edge_steps": (0.2,), "max_step": 0.9}
PIECE_GRID = {"edge_steps": (), "max_step": 0.6}
# A scene over this many triangles is meshed again with the middle spacings scaled by the next
# factor (a three-floor scene can reach ~14k with the spacings above).
TRIANGLE_BUDGET = 12_000
COARSER_GRIDS = (1.0, 1.35, 1.8)


_IN_PLANE = ((1, 2), (0, 2), (0, 1))  # the other two axes of a plane normal to x, y, z
_A_CROSS_B = (1.0, -1.0, 1.0)  # (e_a x e_b) . e_axis: y x z = x, x x z = -y, x x y = z


class _Object:
    """One annotated object: an indexed triangle mesh with planar UVs (metres / TEXTURE_TILE_M) and
    one material, built from axis-aligned rectangles, each a grid of cells (`grid`: the
    grid_lines settings, None for no subdivision). Also keeps, per vertex, its normal and a bake
    point: the vertex nudged 2 mm into its rectangle, so rays from a corner start inside it."""

    def __init__(self, obj_id: int, category: str, region_id: int, material: str, grid=None):
        self.id, self.category, self.region_id, self.material = obj_id, category, region_id, material
        self.grid = grid
        self.verts: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.rects: list[tuple] = []  # (vertex count, axis, normal sign, lo_a, hi_a, lo_b, hi_b)
        self._n = 0

    def _lines(self, lo, hi, cuts=(), subdivide=True, required=()):
        """Grid lines over [lo, hi]: `required` ones always, `cuts` only when subdividing."""
        if self.grid is None or not subdivide:
            return grid_lines(lo, hi, edge_steps=(), max_step=np.inf, cuts=required)
        return grid_lines(lo, hi, cuts=list(cuts) + list(required), **self.grid)

    def quad(self, corners, normal, cuts_a=(), cuts_b=(), subdivide=True):
        """Axis-aligned rectangle given by its 4 corners, facing `normal`; cuts_a / cuts_b: extra
        grid lines along the first / second in-plane axis (x before y before z); subdivide=False:
        two triangles whatever the grid."""
        p = np.asarray(corners, float)
        axis = int(np.argmax(np.abs(normal)))
        a, b = _IN_PLANE[axis]
        if np.ptp(p[:, a]) < 1e-9 or np.ptp(p[:, b]) < 1e-9:
            return  # degenerate
        self.rect_grid(axis, float(p[0, axis]), self._lines(p[:, a].min(), p[:, a].max(), cuts_a, subdivide),
                       self._lines(p[:, b].min(), p[:, b].max(), cuts_b, subdivide), normal)

    def rect_grid(self, axis, coord, a_lines, b_lines, normal, keep=None):
        """Grid cells between consecutive a_lines x b_lines in the plane `axis` = coord (a, b: the
        other two axes in order), facing `normal`; keep (A-1, B-1) bool drops cells (openings)."""
        a, b = _IN_PLANE[axis]
        na, nb = len(a_lines), len(b_lines)
        v = np.empty((na * nb, 3))
        v[:, axis] = coord
        v[:, a] = np.repeat(a_lines, nb)
        v[:, b] = np.tile(b_lines, na)
        q0 = (np.arange(na - 1)[:, None] * nb + np.arange(nb - 1)[None, :])
        if keep is not None:
            q0 = q0[keep]
        q0 = q0.ravel()
        q1, q2, q3 = q0 + nb, q0 + nb + 1, q0 + 1
        # corners in +a, +b order wind towards +axis when a x b points along +axis
        sign = 1.0 if normal[axis] > 0 else -1.0
        if _A_CROSS_B[axis] * sign < 0:
            q1, q3 = q3, q1
        faces = np.stack([q0, q1, q2, q0, q2, q3], 1).reshape(-1, 3)
        if len(faces) == 0:
            return
        if keep is not None and not keep.all():
            used, faces = np.unique(faces, return_inverse=True)  # drop the vertices of dropped cells
            faces = faces.reshape(-1, 3)
            v = v[used]
        self.verts.append(v)
        self.faces.append(faces + self._n)
        self.rects.append((len(v), axis, sign, a_lines[0], a_lines[-1], b_lines[0], b_lines[-1]))
        self._n += len(v)

    def _per_vertex(self):
        """Per vertex: its rectangle's axis, normal sign and in-plane extents (lo_a, hi_a, lo_b, hi_b)."""
        rects = np.array([r[1:] for r in self.rects], float)
        counts = [r[0] for r in self.rects]
        per = np.repeat(rects, counts, axis=0)
        return per[:, 0].astype(int), per[:, 1], per[:, 2:]

    def arrays(self):
        """vertices (V, 3) float32, faces (F, 3) int64, uv (V, 2) float32 (the two in-plane
        coordinates / TEXTURE_TILE_M)."""
        v = np.concatenate(self.verts)
        axis, _, _ = self._per_vertex()
        ab = np.array(_IN_PLANE)[axis]
        rows = np.arange(len(v))
        uv = np.stack([v[rows, ab[:, 0]], v[rows, ab[:, 1]]], 1) / TEXTURE_TILE_M
        return v.astype(np.float32), np.concatenate(self.faces).astype(np.int64), uv.astype(np.float32)

    def bake_inputs(self):
        """bake points (V, 3) (each vertex nudged up to 2 mm into its rectangle) and unit normals
        (V, 3), float64."""
        v = np.concatenate(self.verts)
        axis, sign, ext = self._per_vertex()
        ab = np.array(_IN_PLANE)[axis]
        rows = np.arange(len(v))
        pts = v.copy()
        for k in (0, 1):
            lo, hi = ext[:, 2 * k], ext[:, 2 * k + 1]
            eps = np.minimum(2e-3, (hi - lo) / 4)
            pts[rows, ab[:, k]] = np.clip(v[rows, ab[:, k]], lo + eps, hi - eps)
        normals = np.zeros_like(v)
        normals[rows, axis] = sign
        return pts, normals

    def box(self, b, on_floor=False):
        """Closed box. A box standing on the floor gets its bottom 1 cm up: never coplanar with the
        floor, yet it caps the volume, so a heightfield sees no headroom under a wardrobe or fridge
        (an open-bottomed box taller than the agent would leave walkable floor inside it)."""
        x0, y0, z0, x1, y1, z1 = b
        self.quad([(x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)], (0, 1, 0))
        yb = min(y0 + 0.01, y1) if on_floor else y0
        self.quad([(x0, yb, z0), (x1, yb, z0), (x1, yb, z1), (x0, yb, z1)], (0, -1, 0), subdivide=not on_floor)
        # hidden internal shelves every 0.9 m: navigation that ignores face orientation must not
        # find agent-height headroom on a surface inside a tall closed box either
        ys = yb + 0.9
        while ys < y1 - 0.05:
            self.quad([(x0, ys, z0), (x1, ys, z0), (x1, ys, z1), (x0, ys, z1)], (0, 1, 0), subdivide=False)
            ys += 0.9
        self.quad([(x0, y0, z0), (x0, y1, z0), (x0, y1, z1), (x0, y0, z1)], (-1, 0, 0))
        self.quad([(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)], (1, 0, 0))
        self.quad([(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)], (0, 0, -1))
        self.quad([(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)], (0, 0, 1))


def _wall_side(obj: _Object, axis: str, coord: float, lo: float, hi: float, y: float, height: float,
               normal, openings):
    """Wall at x=coord (axis "x") or z=coord spanning [lo, hi] along the wall, with openings
    [(s0, s1, bottom, top)] from y + bottom to y + top (doors: bottom 0, windows: the sill): one
    grid over the whole side with lines at the openings' edges, the cells inside an opening left
    out (no T-junctions between pieces)."""
    ops = [(max(s0, lo), min(s1, hi), b, t) for s0, s1, b, t in sorted(openings)]
    ops = [(s0, s1, b, t) for s0, s1, b, t in ops if s1 - s0 > 1e-6]
    s_lines = obj._lines(lo, hi, required=[c for s0, s1, _, _ in ops for c in (s0, s1)])
    h_lines = obj._lines(y, y + height, required=[y + v for *_, b, t in ops for v in (b, t)
                                                  if 1e-6 < v < height - 1e-6])
    sm = 0.5 * (s_lines[:-1] + s_lines[1:])
    hm = 0.5 * (h_lines[:-1] + h_lines[1:])
    keep = np.ones((len(sm), len(hm)), bool)
    for s0, s1, b, t in ops:
        keep &= ~(((sm > s0) & (sm < s1))[:, None] & ((hm > y + b) & (hm < y + t))[None, :])
    if axis == "x":  # the plane x = coord: in-plane axes y (heights) then z (along the wall)
        obj.rect_grid(0, coord, h_lines, s_lines, normal, keep.T)
    else:  # z = coord: x (along the wall) then y
        obj.rect_grid(2, coord, s_lines, h_lines, normal, keep)


# Windows: in exterior walls (those whose outside no other room or stair occupies), with an
# outdoor backdrop: a closed niche WINDOW_BACKDROP_M deep behind the opening, textured as foliage
# and sky, so every ray through a window ends at a finite depth on recorded geometry.
WINDOW_SILL_M, WINDOW_TOP_M = 0.9, 2.1  # above the room's floor; the niche's 1.2 m is no headroom
WINDOW_BACKDROP_M = 1.5
WINDOW_SHARE = 0.6  # chance that an exterior wall of at least WINDOW_MIN_WALL_M gets a window
WINDOW_MIN_WALL_M = 2.0
OUTDOOR_MATERIAL = "outdoor"  # a material key of its own, textured outside the other materials' rng stream
_NO_GRID = {"edge_steps": (), "max_step": 100.0}  # the backdrop needs no vertices for baked light


@dataclass
class Window:
    region_id: int
    floor: int
    axis: str  # the wall is the plane x = coord ("x") or z = coord ("z")
    coord: float
    s0: float  # span along the wall
    s1: float
    y0: float  # sill and top, world heights
    y1: float
    outward: int  # +1: the outside is towards +axis

    def niche_box(self) -> tuple:
        """(xmin, ymin, zmin, xmax, ymax, zmax) of the backdrop niche."""
        a, b = sorted((self.coord, self.coord + self.outward * WINDOW_BACKDROP_M))
        if self.axis == "x":
            return (a, self.y0, self.s0, b, self.y1, self.s1)
        return (self.s0, self.y0, a, self.s1, self.y1, b)


def _boxes_overlap(p, q, margin: float = 0.05) -> bool:
    return all(p[k] < q[k + 3] + margin and q[k] < p[k + 3] + margin for k in range(3))


def plan_windows(layout: Layout) -> list[Window]:
    """The scene's windows (see WINDOW_*), from their own random stream of the layout's seed."""
    rng = np.random.default_rng([int(layout.seed), 17])
    doors_of = layout.doors_by_room()
    h = WALL_T / 2
    occupied = []  # what a niche must not enter: every room (with its walls) and stair flight
    for room in layout.rooms:
        x0, z0, x1, z1 = room.outer
        occupied.append((room.region_id, (x0, room.y_floor, z0, x1, room.y_floor + room.wall_height, z1)))
    for st in layout.stairs:
        x0, z0, x1, z1 = st.rect
        occupied.append((-1, (x0, st.y0, z0, x1, st.y0 + st.n_steps * st.rise + 2.5, z1)))
    windows = []
    for room in layout.rooms:
        if not room.has_ceiling:  # a stair shaft
            continue
        x0, z0, x1, z1 = room.rect
        for axis, coord, lo, hi, out in (("x", x0, z0, z1, -1), ("x", x1, z0, z1, 1),
                                          ("z", z0, x0, x1, -1), ("z", z1, x0, x1, 1)):
            draw, where = rng.random(), rng.random()  # two draws per side, whatever is decided
            if hi - lo < WINDOW_MIN_WALL_M or draw > WINDOW_SHARE:
                continue
            width = min(1.4, hi - lo - 1.0)
            c = lo + 0.5 + width / 2 + where * (hi - lo - 1.0 - width)
            w = Window(room.region_id, room.floor, axis, float(coord), float(c - width / 2), float(c + width / 2),
                       room.y_floor + WINDOW_SILL_M, room.y_floor + WINDOW_TOP_M, out)
            if any(d.axis == axis and abs(abs(d.coord - coord) - h) < 1e-6 and d.s0 < w.s1 + 0.2 and d.s1 > w.s0 - 0.2
                   for d in doors_of[room.region_id]):
                continue
            box = w.niche_box()
            # the room's own outer wall band is where the niche starts: only other volumes count
            if any(_boxes_overlap(box, b) for rid, b in occupied if rid != room.region_id):
                continue
            windows.append(w)
    return windows


def _mesh_window(obj: _Object, w: Window) -> None:
    """The backdrop niche behind a window: five rectangles facing into it, written in (across the
    wall, height, along the wall) and mapped to world axes."""
    def world(a, y, s):
        return (a, y, s) if w.axis == "x" else (s, y, a)

    c, D = w.coord, w.coord + w.outward * WINDOW_BACKDROP_M
    y0, y1, s0, s1 = w.y0, w.y1, w.s0, w.s1
    for corners, normal in (
            ([(D, y0, s0), (D, y0, s1), (D, y1, s1), (D, y1, s0)], (-w.outward, 0, 0)),  # the backdrop
            ([(c, y0, s0), (D, y0, s0), (D, y1, s0), (c, y1, s0)], (0, 0, 1)),  # the two sides
            ([(c, y0, s1), (D, y0, s1), (D, y1, s1), (c, y1, s1)], (0, 0, -1)),
            ([(c, y0, s0), (D, y0, s0), (D, y0, s1), (c, y0, s1)], (0, 1, 0)),  # sill and lintel
            ([(c, y1, s0), (D, y1, s0), (D, y1, s1), (c, y1, s1)], (0, -1, 0))):
        obj.quad([world(*p) for p in corners], world(*normal))


def _mesh_layout(layout: Layout, rng: np.random.Generator, subdivide: bool = False, coarser: float = 1.0,
                 windows: tuple = ()):
    """Layout -> list of _Object (ids from 1, in a fixed order) and the texture kind per material.
    subdivide: rectangles become grids (ROOM_GRID, PIECE_GRID, middle spacings x `coarser`) for
    vertex lighting."""
    objects: list[_Object] = []
    materials: dict[str, str] = {}  # material key -> texture kind

    def new(category, region, material, grid=ROOM_GRID):
        if subdivide:
            grid = {**grid, "max_step": grid["max_step"] * coarser}
        o = _Object(len(objects) + 1, category, region, material, grid if subdivide else None)
        objects.append(o)
        return o

    doors_of = layout.doors_by_room()
    ceiling_mat = {}
    for f in range(layout.num_floors):
        ceiling_mat[f] = f"ceiling{f}"
        materials[ceiling_mat[f]] = "plaster"
    materials["frame"] = "wood"
    materials["stairs"] = "wood"
    h = WALL_T / 2
    for room in layout.rooms:
        rid = room.region_id
        fk = f"floor{rid}"
        wk = f"wall{rid}"
        materials[fk] = str(rng.choice(_FLOOR_KIND.get(room.type, _DEFAULT_FLOOR)))
        materials[wk] = str(rng.choice(_WALL_KIND.get(room.type, _DEFAULT_WALL)))
        y = room.y_floor
        floor = new("floor", rid, fk)
        # grid lines at the doorways' sides, where the thresholds meet the floor
        cuts_x = [c for d in doors_of[rid] if d.axis == "z" for c in (d.s0, d.s1)]
        cuts_z = [c for d in doors_of[rid] if d.axis == "x" for c in (d.s0, d.s1)]
        for (x0, z0, x1, z1) in room.floor_rects:
            floor.quad([(x0, y, z0), (x1, y, z0), (x1, y, z1), (x0, y, z1)], (0, 1, 0), cuts_x, cuts_z)
        for d in doors_of[rid]:
            if d.a == rid:  # the threshold under the doorway belongs to room a's floor
                if d.axis == "x":
                    c = [(d.coord - h, y, d.s0), (d.coord + h, y, d.s0), (d.coord + h, y, d.s1), (d.coord - h, y, d.s1)]
                else:
                    c = [(d.s0, y, d.coord - h), (d.s1, y, d.coord - h), (d.s1, y, d.coord + h), (d.s0, y, d.coord + h)]
                floor.quad(c, (0, 1, 0))
        wall = new("wall", rid, wk)
        x0, z0, x1, z1 = room.rect
        sides = (("x", x0, z0, z1, (1, 0, 0)), ("x", x1, z0, z1, (-1, 0, 0)),
                 ("z", z0, x0, x1, (0, 0, 1)), ("z", z1, x0, x1, (0, 0, -1)))
        for axis, coord, lo, hi, normal in sides:
            openings = [(d.s0, d.s1, 0.0, d.height) for d in doors_of[rid]
                        if d.axis == axis and abs(abs(d.coord - coord) - h) < 1e-6 and d.s1 > lo and d.s0 < hi]
            openings += [(w.s0, w.s1, w.y0 - y, w.y1 - y) for w in windows
                         if w.region_id == rid and w.axis == axis and w.coord == coord]
            _wall_side(wall, axis, coord, lo, hi, y, room.wall_height, normal, openings)
        if room.has_ceiling:
            ceil = new("ceiling", rid, ceiling_mat[room.floor])
            yc = y + room.ceiling_height
            ceil.quad([(x0, yc, z0), (x1, yc, z0), (x1, yc, z1), (x0, yc, z1)], (0, -1, 0))
    for d in layout.doors:
        fr = new("door frame", d.a, "frame", PIECE_GRID)
        y, top = d.y_floor, d.y_floor + d.height
        c0, c1 = d.coord - h, d.coord + h
        if d.axis == "x":
            fr.quad([(c0, y, d.s0), (c1, y, d.s0), (c1, top, d.s0), (c0, top, d.s0)], (0, 0, 1))
            fr.quad([(c0, y, d.s1), (c1, y, d.s1), (c1, top, d.s1), (c0, top, d.s1)], (0, 0, -1))
            fr.quad([(c0, top, d.s0), (c1, top, d.s0), (c1, top, d.s1), (c0, top, d.s1)], (0, -1, 0))
        else:
            fr.quad([(d.s0, y, c0), (d.s0, y, c1), (d.s0, top, c1), (d.s0, top, c0)], (1, 0, 0))
            fr.quad([(d.s1, y, c0), (d.s1, y, c1), (d.s1, top, c1), (d.s1, top, c0)], (-1, 0, 0))
            fr.quad([(d.s0, top, c0), (d.s1, top, c0), (d.s1, top, c1), (d.s0, top, c1)], (0, -1, 0))
    for s in layout.stairs:
        st = new("stairs", s.lower_region, "stairs", PIECE_GRID)
        x0, _, x1, _ = s.rect
        zr = s.riser_positions()
        for k in range(s.n_steps):
            ya, yb = s.y0 + k * s.rise, s.y0 + (k + 1) * s.rise
            z = float(zr[k])
            st.quad([(x0, ya, z), (x1, ya, z), (x1, yb, z), (x0, yb, z)], (0, 0, -s.direction))
            if k < s.n_steps - 1:  # the last step's top is the upper landing's floor
                zn = float(zr[k + 1])
                st.quad([(x0, yb, z), (x1, yb, z), (x1, yb, zn), (x0, yb, zn)], (0, 1, 0))
    for fu in layout.furniture:
        key = f"{fu.material}{int(rng.integers(0, 2))}"  # two texture variants per furniture material
        materials.setdefault(f"furn_{key}", fu.material)
        o = new(fu.category, fu.region_id, f"furn_{key}", PIECE_GRID)
        y_floor = layout.room(fu.region_id).y_floor
        for b in fu.boxes:
            o.box(b, on_floor=abs(b[1] - y_floor) < 1e-6)
    for w in windows:  # after the furniture: the ids before are those of a scene without windows
        _mesh_window(new("window", w.region_id, OUTDOOR_MATERIAL, _NO_GRID), w)
    if subdivide:  # the ceiling lights the bake uses, as flat panels (after every other object:
        # the ids of the others are those of the unlit scene)
        for room in layout.rooms:
            if not room.has_ceiling:
                continue
            for lt in ceiling_lights(room.rect, room.y_floor + room.ceiling_height):
                (cx, y, cz), hx, hz = lt.centre, lt.half_u[0], lt.half_v[2]
                lamp = new("ceiling lamp", room.region_id, LAMP_MATERIAL, PIECE_GRID)
                lamp.quad([(cx - hx, y, cz - hz), (cx + hx, y, cz - hz), (cx + hx, y, cz + hz), (cx - hx, y, cz + hz)],
                          (0, -1, 0))
    return objects, materials


LAMP_MATERIAL = "lamp"  # a material key of its own, textured outside the other materials' rng stream


def _object_colours(n: int) -> np.ndarray:
    """(n, 3) distinct uint8 colours, fixed for a given n (like HM3D's random annotation colours)."""
    rng = np.random.default_rng(12345)
    seen, out = set(), []
    while len(out) < n:
        c = tuple(int(v) for v in rng.integers(16, 256, 3))
        if c not in seen:
            seen.add(c)
            out.append(c)
    return np.asarray(out, np.uint8).reshape(n, 3)


def _jpeg_image(pixels: np.ndarray) -> Image.Image:
    """A PIL image whose format is JPEG, so trimesh embeds it as JPEG (small GLBs)."""
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="JPEG", quality=92)
    buf.seek(0)
    img = Image.open(buf)
    img.load()
    return img


def _export_glb(meshes: list[tuple[str, trimesh.Trimesh]]) -> bytes:
    scene = trimesh.Scene()
    for name, mesh in meshes:
        scene.add_geometry(mesh, geom_name=name, node_name=name)
    return scene.export(file_type="glb")


def scene_lights(layout: Layout, params: LightingParams = LightingParams()) -> list:
    """Ceiling lights of every room with a ceiling (a stair shaft is lit from the landing's)."""
    lights = []
    for room in layout.rooms:
        if room.has_ceiling:
            lights += ceiling_lights(room.rect, room.y_floor + room.ceiling_height, params)
    return lights


def daylight_direction(seed: int) -> np.ndarray:
    """Horizontal unit vector the scene's ambient light comes from (as if its windows faced it),
    fixed by the seed: 10-35 degrees off an axis, so walls along x and along z differ."""
    r = np.random.default_rng([int(seed), 11])
    theta = np.deg2rad(r.uniform(10.0, 35.0) * (1 if r.random() < 0.5 else -1) + 90.0 * int(r.integers(0, 4)))
    return np.array([np.cos(theta), 0.0, np.sin(theta)])


def _bake_lighting(layout: Layout, objects: list[_Object], params: LightingParams = LightingParams()) -> dict:
    """object id -> (V, 4) uint8 RGBA light per vertex (datagen.scenes.lighting), baked in the
    scene of all objects' triangles."""
    verts, faces, points, normals, n = [], [], [], [], 0
    glowing = (LAMP_MATERIAL, OUTDOOR_MATERIAL)  # lamp panels, the daylight behind windows
    lit = [o for o in objects if o.material not in glowing]
    for o in lit:
        v, f, _ = o.arrays()
        verts.append(v)
        faces.append(f + n)
        pts, nrm = o.bake_inputs()
        points.append(pts)
        normals.append(nrm)
        n += len(v)
    # the lamp panels neither cast shadows nor occlude the ceiling (they stand for the light), the
    # window backdrops let the sky in; both show at full texture brightness
    linear = bake_vertex_light(np.concatenate(verts), np.concatenate(faces), np.concatenate(points),
                               np.concatenate(normals), scene_lights(layout, params), params,
                               ambient_direction=daylight_direction(layout.seed))
    rgba = tone_map(linear, params)
    out, start = {}, 0
    for o, v in zip(lit, verts):
        out[o.id] = rgba[start:start + len(v)]
        start += len(v)
    for o in objects:
        if o.material in glowing:
            out[o.id] = np.full((o._n, 4), 255, np.uint8)
    return out


# ---------------------------------------------------------------- parameters
def resolve_params(preset: str, rng: np.random.Generator, params: dict) -> dict:
    """Preset defaults overridden by `params`; ranges (lo, hi) are drawn from `rng`."""
    if preset not in PRESET_DEFAULTS:
        raise SceneGenerationError(f"unknown preset '{preset}'; choose one of {list(PRESETS)}")
    allowed = set(PRESET_DEFAULTS[preset]) | {"texture_size", "min_route_m", "scene_id", "windows"}
    unknown = sorted(set(params) - allowed)
    if unknown:
        raise SceneGenerationError(f"unknown parameter(s) {unknown} for preset '{preset}'; valid: {sorted(allowed)}")
    merged = dict(PRESET_DEFAULTS[preset])
    merged.update({k: v for k, v in params.items() if k in PRESET_DEFAULTS[preset]})
    out = {}
    for key in sorted(merged):
        v = merged[key]
        if not isinstance(v, (str, bytes)) and hasattr(v, "__len__"):
            v = list(v)  # tuples, lists, and OmegaConf ListConfig from YAML
            if len(v) != 2:
                raise SceneGenerationError(f"parameter '{key}': give a value or a [lo, hi] range, got {v}")
        if isinstance(v, list):
            lo, hi = v
            v = int(rng.integers(int(lo), int(hi) + 1)) if isinstance(lo, int) and isinstance(hi, int) else float(rng.uniform(lo, hi))
        out[key] = v
    if out["ceiling_height"] < 2.5:
        raise SceneGenerationError(f"ceiling_height {out['ceiling_height']} < 2.5 m (agents need the clearance)")
    if not 1 <= int(out["floors"]) <= 3:
        raise SceneGenerationError(f"floors must be 1..3, got {out['floors']}")
    if not isinstance(out["lighting"], (bool, np.bool_)):
        raise SceneGenerationError(f"parameter 'lighting' must be true or false, got {out['lighting']!r}")
    out["lighting"] = bool(out["lighting"])
    out["windows"] = params.get("windows", True)
    if not isinstance(out["windows"], (bool, np.bool_)):
        raise SceneGenerationError(f"parameter 'windows' must be true or false, got {out['windows']!r}")
    out["windows"] = bool(out["windows"])
    out["texture_size"] = int(params.get("texture_size", TEXTURE_SIZE))
    out["min_route_m"] = float(params.get("min_route_m", 12.0))
    return out


# ---------------------------------------------------------------- entry point
def plan_scene(seed: int, preset: str, params: dict):
    """The layout of generate(seed, preset, **params) with its furniture: (layout, resolved params,
    longest route estimate, its room pair, the rng in the state meshing starts from)."""
    rng = np.random.default_rng([int(seed), PRESETS.index(preset) if preset in PRESETS else 99])
    p = resolve_params(preset, rng, params)
    layout, route, pair = None, 0.0, (0, 0)
    for _attempt in range(6):
        try:
            layout = plan_layout(preset, int(seed), rng, p)
        except (ValueError, RuntimeError) as e:
            raise SceneGenerationError(f"{preset} seed {seed}: {e}") from e
        route, pair = room_graph_longest_route(layout)
        if route >= p["min_route_m"]:
            break
        p["length"] = float(p["length"]) + 2.0  # grow deterministically until routes are long enough
    if route < p["min_route_m"]:
        raise SceneGenerationError(f"seed {seed}: longest room-to-room route {route:.1f} m < {p['min_route_m']} m")
    if p["furniture"]:
        place_furniture(layout, rng)
    return layout, p, route, pair, rng


def mesh_scene(layout: Layout, rng: np.random.Generator, lighting: bool, windows: tuple = ()):
    """(objects, materials) of a layout with `windows`; with lighting, subdivided for the bake and
    meshed again with coarser grids (COARSER_GRIDS) while over TRIANGLE_BUDGET triangles."""
    for coarser in COARSER_GRIDS if lighting else (1.0,):
        # a copy of rng per try: every try draws the same materials
        objects, materials = _mesh_layout(layout, copy.deepcopy(rng), subdivide=lighting, coarser=coarser,
                                          windows=windows)
        if sum(len(f) for o in objects for f in o.faces) <= TRIANGLE_BUDGET:
            break
    return objects, materials


def generate(seed: int, out_dir, preset: str = "apartment", **params) -> SceneDescription:
    """Generate one scene (see the module docstring). `params` override PRESET_DEFAULTS[preset]
    (floors, style, rooms, length, depth, ceiling_height, furniture; scalars or (lo, hi) ranges;
    lighting: bake ambient occlusion and ceiling lights into COLOR_0, true by default; windows:
    windows with an outdoor backdrop in exterior walls, true by default)
    plus texture_size (px), min_route_m (room-graph route the layout must reach; grown until it
    does) and scene_id (default "proc-<preset>-<seed>")."""
    layout, p, route, pair, rng = plan_scene(seed, preset, params)
    scene_id = str(params.get("scene_id", f"proc-{preset}-{seed}"))
    windows = plan_windows(layout) if p["windows"] else []
    objects, materials = mesh_scene(layout, rng, p["lighting"], windows)
    light_of = _bake_lighting(layout, objects) if p["lighting"] else {}
    tex_rng = np.random.default_rng([int(seed), 7])
    images = {key: _jpeg_image(make_texture(kind, tex_rng, p["texture_size"])) for key, kind in sorted(materials.items())}
    if any(o.material == LAMP_MATERIAL for o in objects):  # near-white, from its own rng
        images[LAMP_MATERIAL] = _jpeg_image(make_texture("lamp", np.random.default_rng([int(seed), 13]), 32))
    if windows:  # the view out, from its own rng
        images[OUTDOOR_MATERIAL] = _jpeg_image(make_texture("outdoor", np.random.default_rng([int(seed), 19]),
                                                            p["texture_size"]))
    mats = {key: trimesh.visual.material.PBRMaterial(name=key, baseColorTexture=img, metallicFactor=0.0,
                                                      roughnessFactor=1.0)
            for key, img in images.items()}
    colours = _object_colours(len(objects))
    textured, semantic = [], []
    n_tris = 0
    for o, col in zip(objects, colours):
        v, faces, uv = o.arrays()
        n_tris += len(faces)
        name = f"obj{o.id:04d}_{o.category.replace(' ', '_')}_r{o.region_id}"
        tm = trimesh.Trimesh(v, faces, process=False,
                             visual=trimesh.visual.TextureVisuals(uv=uv, material=mats[o.material]))
        if o.id in light_of:  # glTF COLOR_0: the renderer multiplies the texture by it
            tm.visual.vertex_attributes["color"] = light_of[o.id]
        rgba = np.concatenate([col, [255]]).astype(np.uint8)
        sm = trimesh.Trimesh(v, faces, process=False,
                             visual=trimesh.visual.ColorVisuals(vertex_colors=np.tile(rgba, (len(v), 1))))
        textured.append((name, tm))
        semantic.append((name, sm))
    folder = Path(out_dir) / scene_id
    folder.mkdir(parents=True, exist_ok=True)
    mesh_path = folder / f"{scene_id}.glb"
    sem_mesh_path = folder / f"{scene_id}.semantic.glb"
    sem_txt_path = folder / f"{scene_id}.semantic.txt"
    rooms_path = folder / f"{scene_id}.rooms.json"
    preview_path = folder / "preview.png"
    atomic_write_bytes(mesh_path, _export_glb(textured))
    atomic_write_bytes(sem_mesh_path, _export_glb(semantic))
    lines = [SEMANTIC_HEADER]
    for o, col in zip(objects, colours):
        lines.append(f'{o.id},{col[0]:02X}{col[1]:02X}{col[2]:02X},"{o.category}",{o.region_id}')
    atomic_write_text(sem_txt_path, "\n".join(lines) + "\n")
    rooms_doc = _rooms_json(layout, scene_id, preset, int(seed), p, route, pair, n_tris, len(objects))
    rooms_doc["windows"] = [{"region_id": w.region_id, "floor": w.floor, "axis": w.axis, "coord": round(w.coord, 4),
                             "span": _r((w.s0, w.s1)), "sill_y": round(w.y0, 4), "top_y": round(w.y1, 4),
                             "outward": w.outward, "backdrop_box": _r(w.niche_box())} for w in windows]
    atomic_write_text(rooms_path, json.dumps(rooms_doc, indent=1) + "\n")
    from .preview import render_plan  # matplotlib-free PIL drawing
    with atomic_path(preview_path) as tmp:
        render_plan(layout, rooms_doc).save(tmp, format="PNG")
    log.info("generated %s: %d rooms, %d floors, %d objects, %d triangles, route %.1f m",
             scene_id, len(layout.rooms), layout.num_floors, len(objects), n_tris, route)
    return SceneDescription(
        scene_id=scene_id, mesh_path=mesh_path, semantic_txt_path=sem_txt_path, semantic_mesh_path=sem_mesh_path,
        navmesh_path=None, scene_dataset_config=None, category=preset,
        metadata={"source": "procedural", "preset": preset, "seed": int(seed), "floors": layout.num_floors,
                  "regions": len(layout.rooms), "num_objects": len(objects), "num_triangles": n_tris,
                  "rooms_json": str(rooms_path), "preview": str(preview_path),
                  "longest_route_estimate_m": round(route, 3)})


def _r(v) -> list:
    return [round(float(x), 4) for x in v]


def _rooms_json(layout: Layout, scene_id, preset, seed, p, route, pair, n_tris, n_objects) -> dict:
    rooms = []
    for r in layout.rooms:
        x0, z0, x1, z1 = r.rect
        top = r.y_floor + r.wall_height
        rooms.append({"region_id": r.region_id, "name": r.name, "type": r.type, "floor": r.floor,
                      "bbox_min": _r((x0, r.y_floor, z0)), "bbox_max": _r((x1, top, z1)),
                      "floor_rects": [_r(fr) for fr in r.floor_rects], "y_floor": round(r.y_floor, 4),
                      "ceiling_height": round(r.ceiling_height, 4), "has_ceiling": r.has_ceiling})
    doors = [{"floor": d.floor, "regions": [d.a, d.b], "axis": d.axis, "coord": round(d.coord, 4),
              "span": _r((d.s0, d.s1)), "height": round(d.height, 4), "centre": _r(d.centre())} for d in layout.doors]
    stairs = [{"floor": s.floor, "lower_region": s.lower_region, "upper_region": s.upper_region,
               "rect": _r(s.rect), "direction": s.direction, "n_steps": s.n_steps, "rise": round(s.rise, 4),
               "tread": round(s.tread, 4), "y0": round(s.y0, 4)} for s in layout.stairs]
    furniture = [{"category": f.category, "region_id": f.region_id, "footprint": _r(f.footprint),
                  "height": round(max(b[4] for b in f.boxes) - min(b[1] for b in f.boxes), 4)} for f in layout.furniture]
    floors = [{"index": f, "y": round(layout.floor_y(f), 4), "ceiling_height": round(layout.ceiling_height, 4)}
              for f in range(layout.num_floors)]
    params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in p.items()}
    return {"scene_id": scene_id, "generator_version": GENERATOR_VERSION, "preset": preset, "seed": seed,
            "params": params, "floor_height": round(layout.floor_height, 4), "floors": floors, "rooms": rooms,
            "doors": doors, "stairs": stairs, "furniture": furniture,
            "longest_route_estimate_m": round(route, 3), "longest_route_regions": list(pair),
            "num_triangles": n_tris, "num_objects": n_objects}


def load_rooms(scene: SceneDescription) -> Optional[dict]:
    """The rooms sidecar of a procedural scene (None for other scenes)."""
    path = scene.metadata.get("rooms_json")
    if not path:
        cand = Path(scene.mesh_path).with_name(f"{scene.scene_id}.rooms.json")
        path = cand if cand.exists() else None
    if path is None:
        return None
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SceneGenerationError(f"{path}: cannot read rooms sidecar: {e}") from e


__all__ = ["generate", "resolve_params", "plan_scene", "mesh_scene", "scene_lights", "load_rooms",
           "SceneGenerationError", "PRESETS", "SEMANTIC_HEADER", "TRIANGLE_BUDGET"]
