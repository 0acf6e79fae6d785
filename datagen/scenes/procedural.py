"""Procedural multi-room scenes written like HM3D scenes.

`generate(seed, out_dir, preset=..., **params)` plans a layout (`layout.py`), meshes it into
per-object triangle soups (each room's floor, walls and ceiling, door frames, stairs, furniture),
textures every surface with a procedural image (`textures.py`), and writes
`out_dir/<scene_id>/`:
  <scene_id>.glb           textured mesh (glTF Y-up, metres; one node per annotated object;
                           UVs are metres / TEXTURE_TILE_M with the default REPEAT sampler, so
                           readers must wrap UVs)
  <scene_id>.semantic.glb  the same geometry, vertex-coloured with each object's unique colour
  <scene_id>.semantic.txt  HM3D format: header, then `id,HEXCOLOR,"category",region_id`
  <scene_id>.rooms.json    rooms (region id, name, type, floor, boxes), doors, stairs, floors
  preview.png              top-down plan per floor
and returns the `SceneDescription` that the HM3D reader returns for scanned scenes.
Same seed and params give byte-identical files. Torch-free.
"""
from __future__ import annotations

import io
import json
import logging
from pathlib import Path
from typing import Optional

import numpy as np
import trimesh
from PIL import Image

from slamformer.core.io import atomic_path, atomic_write_bytes, atomic_write_text
from .base import SceneDescription
from .layout import (PRESET_DEFAULTS, PRESETS, WALL_T, Layout, place_furniture, plan_layout,
                     room_graph_longest_route)
from .textures import TEXTURE_SIZE, TEXTURE_TILE_M, make_texture

log = logging.getLogger(__name__)

SEMANTIC_HEADER = "HM3D Semantic Annotations"
GENERATOR_VERSION = "1"

_FLOOR_KIND = {"bathroom": ["tiles"], "kitchen": ["tiles", "wood"], "hallway": ["tiles", "wood"],
               "staircase": ["wood", "tiles"], "landing": ["wood", "tiles"], "storage room": ["tiles", "plaster"]}
_WALL_KIND = {"bathroom": ["tiles", "plaster"], "kitchen": ["tiles", "plaster", "wallpaper_stripes"],
              "storage room": ["brick", "plaster"]}
_DEFAULT_FLOOR = ["wood", "carpet", "tiles"]
_DEFAULT_WALL = ["wallpaper_stripes", "wallpaper_damask", "plaster", "brick"]


class SceneGenerationError(RuntimeError):
    """Invalid preset/parameters, or a layout that cannot meet its guarantees."""


# ---------------------------------------------------------------- mesh pieces
class _Object:
    """One annotated object: triangles with planar UVs (metres) and one material."""

    def __init__(self, obj_id: int, category: str, region_id: int, material: str):
        self.id, self.category, self.region_id, self.material = obj_id, category, region_id, material
        self.verts: list[np.ndarray] = []
        self.uvs: list[np.ndarray] = []

    def quad(self, corners, normal):
        """Axis-aligned rectangle from 4 corners in order around it, wound to face `normal`."""
        p = np.asarray(corners, float)
        n = np.cross(p[1] - p[0], p[2] - p[0])
        if np.dot(n, normal) < 0:
            p = p[[0, 3, 2, 1]]
        if np.linalg.norm(n) < 1e-12:
            return
        axis = int(np.argmax(np.abs(normal)))
        other = [a for a in range(3) if a != axis]
        tris = p[[0, 1, 2, 0, 2, 3]]
        self.verts.append(tris)
        self.uvs.append(tris[:, other] / TEXTURE_TILE_M)

    def box(self, b, on_floor=False):
        """Closed box. A box standing on the floor gets its bottom 1 cm up: never coplanar with the
        floor, yet it caps the volume, so a heightfield sees no headroom under a wardrobe or fridge
        (an open-bottomed box taller than the agent would leave walkable floor inside it)."""
        x0, y0, z0, x1, y1, z1 = b
        self.quad([(x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)], (0, 1, 0))
        yb = min(y0 + 0.01, y1) if on_floor else y0
        self.quad([(x0, yb, z0), (x1, yb, z0), (x1, yb, z1), (x0, yb, z1)], (0, -1, 0))
        # hidden internal shelves every 0.9 m: navigation that ignores face orientation must not
        # find agent-height headroom on a surface inside a tall closed box either
        ys = yb + 0.9
        while ys < y1 - 0.05:
            self.quad([(x0, ys, z0), (x1, ys, z0), (x1, ys, z1), (x0, ys, z1)], (0, 1, 0))
            ys += 0.9
        self.quad([(x0, y0, z0), (x0, y1, z0), (x0, y1, z1), (x0, y0, z1)], (-1, 0, 0))
        self.quad([(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)], (1, 0, 0))
        self.quad([(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)], (0, 0, -1))
        self.quad([(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)], (0, 0, 1))

    def arrays(self):
        v = np.concatenate(self.verts).astype(np.float32)
        uv = np.concatenate(self.uvs).astype(np.float32)
        faces = np.arange(len(v), dtype=np.int64).reshape(-1, 3)
        return v, faces, uv


def _wall_side(obj: _Object, axis: str, coord: float, lo: float, hi: float, y: float, height: float,
               normal, openings):
    """Wall at x=coord (axis "x") or z=coord spanning [lo, hi] along the wall, with openings
    [(s0, s1, h)], as rectangles: full-height pieces between openings, lintel pieces above."""
    def rect(s0, s1, h0, h1):
        if s1 - s0 < 1e-6 or h1 - h0 < 1e-6:
            return
        if axis == "x":
            c = [(coord, h0, s0), (coord, h0, s1), (coord, h1, s1), (coord, h1, s0)]
        else:
            c = [(s0, h0, coord), (s1, h0, coord), (s1, h1, coord), (s0, h1, coord)]
        obj.quad(c, normal)
    s = lo
    for s0, s1, h in sorted(openings):
        s0, s1 = max(s0, lo), min(s1, hi)
        rect(s, s0, y, y + height)
        rect(s0, s1, y + h, y + height)
        s = s1
    rect(s, hi, y, y + height)


def _mesh_layout(layout: Layout, rng: np.random.Generator):
    """Layout -> list of _Object (ids from 1, in a fixed order) and the texture kind per material."""
    objects: list[_Object] = []
    materials: dict[str, str] = {}  # material key -> texture kind

    def new(category, region, material):
        o = _Object(len(objects) + 1, category, region, material)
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
        for (x0, z0, x1, z1) in room.floor_rects:
            floor.quad([(x0, y, z0), (x1, y, z0), (x1, y, z1), (x0, y, z1)], (0, 1, 0))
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
            openings = [(d.s0, d.s1, d.height) for d in doors_of[rid]
                        if d.axis == axis and abs(abs(d.coord - coord) - h) < 1e-6 and d.s1 > lo and d.s0 < hi]
            _wall_side(wall, axis, coord, lo, hi, y, room.wall_height, normal, openings)
        if room.has_ceiling:
            ceil = new("ceiling", rid, ceiling_mat[room.floor])
            yc = y + room.ceiling_height
            ceil.quad([(x0, yc, z0), (x1, yc, z0), (x1, yc, z1), (x0, yc, z1)], (0, -1, 0))
    for d in layout.doors:
        fr = new("door frame", d.a, "frame")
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
        st = new("stairs", s.lower_region, "stairs")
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
        o = new(fu.category, fu.region_id, f"furn_{key}")
        y_floor = layout.room(fu.region_id).y_floor
        for b in fu.boxes:
            o.box(b, on_floor=abs(b[1] - y_floor) < 1e-6)
    return objects, materials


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


# ---------------------------------------------------------------- parameters
def resolve_params(preset: str, rng: np.random.Generator, params: dict) -> dict:
    """Preset defaults overridden by `params`; ranges (lo, hi) are drawn from `rng`."""
    if preset not in PRESET_DEFAULTS:
        raise SceneGenerationError(f"unknown preset '{preset}'; choose one of {list(PRESETS)}")
    allowed = set(PRESET_DEFAULTS[preset]) | {"texture_size", "min_route_m", "scene_id"}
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
    out["texture_size"] = int(params.get("texture_size", TEXTURE_SIZE))
    out["min_route_m"] = float(params.get("min_route_m", 12.0))
    return out


# ---------------------------------------------------------------- entry point
def generate(seed: int, out_dir, preset: str = "apartment", **params) -> SceneDescription:
    """Generate one scene (see the module docstring). `params` override PRESET_DEFAULTS[preset]
    (floors, style, rooms, length, depth, ceiling_height, furniture; scalars or (lo, hi) ranges)
    plus texture_size (px), min_route_m (room-graph route the layout must reach; grown until it
    does) and scene_id (default "proc-<preset>-<seed>")."""
    rng = np.random.default_rng([int(seed), PRESETS.index(preset) if preset in PRESETS else 99])
    p = resolve_params(preset, rng, params)
    scene_id = str(params.get("scene_id", f"proc-{preset}-{seed}"))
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
    objects, materials = _mesh_layout(layout, rng)
    tex_rng = np.random.default_rng([int(seed), 7])
    images = {key: _jpeg_image(make_texture(kind, tex_rng, p["texture_size"])) for key, kind in sorted(materials.items())}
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


__all__ = ["generate", "resolve_params", "load_rooms", "SceneGenerationError", "PRESETS", "SEMANTIC_HEADER",
           ]
