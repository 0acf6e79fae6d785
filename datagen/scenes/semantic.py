"""HM3D-style semantic annotations: the `.semantic.txt` parser and region (room) lookup.

HM3D has no room polygons: each annotated object in `<scene>.semantic.glb` has a unique colour,
and `<scene>.semantic.txt` maps colour -> (object id, category, region id). `RegionLookup`
infers the room of a world point from the objects around it:
  1. cast a ray straight down from the point; the first annotated face below (within
     `max_drop` metres) gives its object's region, e.g. the floor under a camera;
  2. otherwise, the region of the nearest annotated surface sample within `radius` metres
     (a KD-tree over face centroids plus area-weighted surface samples);
  3. otherwise -1.
Face colours are read from vertex colours (per-face / per-vertex, what the procedural generator
writes) or, for textured semantic meshes (as in some HM3D releases), by sampling the texture
at each face's centroid UV (nearest texel, UVs wrapped; only the base colour texture). Faces whose colour is not in the txt
are unannotated and ignored. Imports numpy, scipy, trimesh (embreex when installed); never torch,
and never a scene reader (datagen.scenes.hm3d imports this module, not the other way round).
"""
from __future__ import annotations

import csv
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from .base import SceneDescription

log = logging.getLogger(__name__)


class SemanticError(RuntimeError):
    """Unreadable or inconsistent semantic files (the message names the file)."""


@dataclass(frozen=True)
class SemanticObject:
    """One line of a `.semantic.txt`: object id, colour (r, g, b), category, region id."""
    id: int
    color: tuple
    category: str
    region_id: int


def parse_semantic_txt(path) -> list[SemanticObject]:
    """Objects of an HM3D `.semantic.txt`: a header line, then `id,HEXCOLOR,"category",region_id`.
    Raises SemanticError naming the file and line for anything malformed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SemanticError(f"{path}: semantic annotation file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SemanticError(f"{path}: cannot read: {e}") from e
    lines = text.splitlines()
    if not lines:
        raise SemanticError(f"{path}: empty file (expected a header line and object lines)")
    objects, ids = [], set()
    for lineno, row in enumerate(csv.reader(lines[1:]), start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 4:
            raise SemanticError(f"{path}:{lineno}: expected 4 fields id,HEXCOLOR,\"category\",region_id, got {len(row)}")
        sid, hexcol, category, sreg = (c.strip() for c in row)
        try:
            obj_id, region = int(sid), int(sreg)
        except ValueError:
            raise SemanticError(f"{path}:{lineno}: object id and region id must be integers, got {sid!r}, {sreg!r}") from None
        if not re.fullmatch(r"[0-9A-Fa-f]{6}", hexcol):
            raise SemanticError(f"{path}:{lineno}: colour must be 6 hex digits, got {hexcol!r}")
        if obj_id in ids:
            raise SemanticError(f"{path}:{lineno}: duplicate object id {obj_id}")
        ids.add(obj_id)
        colour = tuple(int(hexcol[i:i + 2], 16) for i in (0, 2, 4))
        objects.append(SemanticObject(obj_id, colour, category, region))
    if not objects:
        raise SemanticError(f"{path}: no objects after the header")
    return objects


def _face_colours(mesh: trimesh.Trimesh, path) -> np.ndarray:
    """(F, 3) uint8 colour of each face, from vertex colours or the texture at centroid UVs."""
    vis = mesh.visual
    if isinstance(vis, trimesh.visual.ColorVisuals):
        if vis.kind == "vertex":
            # annotation colours are constant per face; take the first corner's
            return np.asarray(vis.vertex_colors)[mesh.faces[:, 0], :3].astype(np.uint8)
        return np.asarray(vis.face_colors)[:, :3].astype(np.uint8)
    if isinstance(vis, trimesh.visual.TextureVisuals):
        img = getattr(vis.material, "baseColorTexture", None) or getattr(vis.material, "image", None)
        if img is None or vis.uv is None:
            raise SemanticError(f"{path}: textured semantic mesh without texture image or UVs")
        tex = np.asarray(img.convert("RGB"))
        uv = np.asarray(vis.uv)[mesh.faces].mean(axis=1)
        h, w = tex.shape[:2]
        # trimesh flips glTF's V on load (origin bottom-left, row 0 = v 1); wrap like REPEAT
        col = np.floor((uv[:, 0] % 1.0) * w).astype(int).clip(0, w - 1)
        row = np.floor(((1.0 - uv[:, 1]) % 1.0) * h).astype(int).clip(0, h - 1)
        return tex[row, col]
    raise SemanticError(f"{path}: semantic mesh has no vertex colours or texture")


def _pack(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb, np.int64)
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]


class RegionLookup:
    """Which annotated region (room) a world point is in. See the module docstring."""

    def __init__(self, mesh: trimesh.Trimesh, face_object: np.ndarray, objects: list[SemanticObject],
                 max_drop: float = 4.0, radius: float = 1.5, samples_per_m2: float = 20.0):
        self.objects = {o.id: o for o in objects}
        self.max_drop, self.radius = float(max_drop), float(radius)
        keep = face_object >= 0
        self.mesh = mesh.submesh([np.nonzero(keep)[0]], append=True) if not keep.all() else mesh
        self.face_object = face_object[keep]
        region_of_obj = {o.id: o.region_id for o in objects}
        self.face_region = np.array([region_of_obj[i] for i in self.face_object], np.int64)
        # KD-tree samples: centroids, plus area-weighted points so large faces (floors, walls) are
        # represented away from their centroid too
        pts = [self.mesh.triangles_center]
        regs = [self.face_region]
        n = int(min(200_000, max(0.0, self.mesh.area) * samples_per_m2))
        if n > 0 and len(self.mesh.faces):
            sp, fi = trimesh.sample.sample_surface(self.mesh, n, seed=0)
            pts.append(sp)
            regs.append(self.face_region[fi])
        self._tree_regions = np.concatenate(regs)
        self._tree = cKDTree(np.concatenate(pts))
        self._ray = self.mesh.ray  # embree-backed when embreex is installed

    @classmethod
    def from_files(cls, semantic_mesh_path, semantic_txt_path, **kw) -> "RegionLookup":
        objects = parse_semantic_txt(semantic_txt_path)
        path = Path(semantic_mesh_path)
        if not path.is_file():
            raise SemanticError(f"{path}: semantic mesh not found")
        try:
            scene = trimesh.load(path, force="scene")
        except Exception as e:  # trimesh raises many types for corrupt files
            raise SemanticError(f"{path}: cannot load semantic mesh: {e}") from e
        by_colour = {}
        for o in objects:
            by_colour.setdefault(int(_pack(np.array(o.color))), o.id)
        meshes, face_obj = [], []
        for geom in scene.dump():
            if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
                continue
            # map each distinct colour once: real HM3D semantic meshes have ~1e6 faces
            uniq, inverse = np.unique(_pack(_face_colours(geom, path)), return_inverse=True)
            ids = np.array([by_colour.get(int(c), -1) for c in uniq], np.int64)
            face_obj.append(ids[inverse.reshape(-1)])
            meshes.append(trimesh.Trimesh(geom.vertices, geom.faces, process=False))
        if not meshes:
            raise SemanticError(f"{path}: semantic mesh has no triangles")
        face_object = np.concatenate(face_obj)
        if not (face_object >= 0).any():
            raise SemanticError(f"{path}: no face colour matches an object of {semantic_txt_path}")
        mesh = trimesh.util.concatenate(meshes)
        unmatched = float((face_object < 0).mean())
        if unmatched > 0:
            log.debug("%s: %.1f%% of faces carry no annotated colour", path, 100 * unmatched)
        return cls(mesh, face_object, objects, **kw)

    @classmethod
    def from_scene(cls, scene: SceneDescription, **kw) -> "RegionLookup":
        if scene.semantic_mesh_path is None or scene.semantic_txt_path is None:
            raise SemanticError(f"scene {scene.scene_id} has no semantic annotations (semantic.glb + semantic.txt)")
        return cls.from_files(scene.semantic_mesh_path, scene.semantic_txt_path, **kw)

    def regions(self) -> list[int]:
        """Sorted region ids that annotated objects belong to (-1, unassigned, left out)."""
        return sorted({o.region_id for o in self.objects.values() if o.region_id >= 0})

    def region_of(self, point) -> int:
        """Region id of one world point (3,); -1 where unknown."""
        return int(self.regions_of(np.asarray(point, float).reshape(1, 3))[0])

    def regions_of(self, points) -> np.ndarray:
        """(N,) region ids of world points (N, 3)."""
        pts = np.asarray(points, float).reshape(-1, 3)
        out = np.full(len(pts), -1, np.int64)
        if len(pts) == 0:
            return out
        origins = pts + np.array([0.0, 0.02, 0.0])  # a point lying on a floor still hits it
        dirs = np.tile([0.0, -1.0, 0.0], (len(pts), 1))
        tri, ray_idx, locs = self._ray.intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
        if len(tri):
            drop = origins[ray_idx, 1] - locs[:, 1]
            ok = drop <= self.max_drop + 0.02
            reg = self.face_region[tri[ok]]
            valid = reg >= 0
            out[ray_idx[ok][valid]] = reg[valid]
        todo = np.nonzero(out < 0)[0]
        if len(todo):
            dist, idx = self._tree.query(pts[todo], distance_upper_bound=self.radius)
            hit = np.isfinite(dist)
            out[todo[hit]] = self._tree_regions[idx[hit]]
        return out
