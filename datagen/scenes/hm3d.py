"""HM3D reader: find scenes of a split in the layout of shared/reference/DATASETS.md and parse
their semantic annotations.

    <root>/<split>/<NNNNN>-<sceneId>/<sceneId>.glb            "glb" release (trimesh-loadable)
                                     <sceneId>.basis.glb      "habitat" release (habitat-sim only)
                                     <sceneId>.basis.navmesh
                                     <sceneId>.semantic.glb / <sceneId>.semantic.txt (annotated subset)
    <root>/<split>/hm3d_basis.scene_dataset_config.json, hm3d_annotated_basis.scene_dataset_config.json

`scan_split` returns a `ScanReport` (scenes found, folders skipped with the reason naming the
file, warnings); `discover` returns the scenes and logs the rest. `mesh_path` is the `.glb` when
present (the builtin backend needs it), else the `.basis.glb` (habitat only); both are recorded
in `metadata`. `write_scene_folder` puts a procedural scene into this layout (for tests and for
running procedural scenes through the same path). Imports the stdlib and `.semantic` (which owns
the semantic format, `.semantic.txt` parser included, and never imports this module); never torch.
"""
from __future__ import annotations

import hashlib
import json
import logging
import re
import shutil
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from .base import SceneDescription
from .semantic import RegionLookup, SemanticError, SemanticObject, parse_semantic_txt  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)

SCENE_DIR_RE = re.compile(r"^(\d{5})-([A-Za-z0-9]+)$")
CONFIG_BASIS = "hm3d_basis.scene_dataset_config.json"
CONFIG_ANNOTATED = "hm3d_annotated_basis.scene_dataset_config.json"


class HM3DError(RuntimeError):
    """A missing or corrupt HM3D file; the message names it."""


@dataclass
class ScanReport:
    """What `scan_split` found: scenes, skipped folders `(path, reason)`, and warnings `(path, reason)`
    for scenes kept with something left out (e.g. half of a semantic pair)."""
    root: Path
    split: str
    scenes: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    def summary(self) -> str:
        sem = sum(1 for s in self.scenes if s.semantic_txt_path is not None)
        return (f"HM3D {self.split} at {self.root}: {len(self.scenes)} scenes ({sem} annotated), "
                f"{len(self.skipped)} skipped, {len(self.warnings)} warnings")


def check_glb(path) -> None:
    """Cheap structural check of a binary glTF: magic, version 2, declared length = file size."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(12)
        size = path.stat().st_size
    except OSError as e:
        raise HM3DError(f"{path}: cannot read: {e}") from e
    if len(head) < 12:
        raise HM3DError(f"{path}: corrupt GLB (only {len(head)} bytes)")
    magic, version, length = struct.unpack("<4sII", head)
    if magic != b"glTF":
        raise HM3DError(f"{path}: corrupt GLB (bad magic {magic!r}, expected b'glTF')")
    if version != 2:
        raise HM3DError(f"{path}: unsupported glTF version {version} (need 2)")
    if length != size:
        raise HM3DError(f"{path}: corrupt GLB (header says {length} bytes, file has {size}; truncated?)")


def load_scene_folder(folder, split: Optional[str] = None) -> tuple[SceneDescription, list]:
    """The SceneDescription of one `<NNNNN>-<sceneId>` folder and its warnings; HM3DError
    (naming the file) when the folder has no usable mesh or a corrupt file."""
    folder = Path(folder)
    m = SCENE_DIR_RE.match(folder.name)
    if not m:
        raise HM3DError(f"{folder}: not an HM3D scene folder name (expected NNNNN-<sceneId>)")
    index, sid = m.group(1), m.group(2)
    glb, basis = folder / f"{sid}.glb", folder / f"{sid}.basis.glb"
    navmesh = folder / f"{sid}.basis.navmesh"
    sem_glb, sem_txt = folder / f"{sid}.semantic.glb", folder / f"{sid}.semantic.txt"
    warnings = []
    if not glb.is_file() and not basis.is_file():
        raise HM3DError(f"{glb}: missing (neither {glb.name} nor {basis.name} in {folder})")
    for p in (glb, basis, sem_glb):
        if p.is_file():
            check_glb(p)
    objects = None
    if sem_txt.is_file() and sem_glb.is_file():
        try:
            objects = parse_semantic_txt(sem_txt)
        except SemanticError as e:
            raise HM3DError(str(e)) from e
    elif sem_txt.is_file() or sem_glb.is_file():
        present, absent = (sem_txt, sem_glb) if sem_txt.is_file() else (sem_glb, sem_txt)
        warnings.append((str(absent), f"missing while {present.name} exists; semantics ignored"))
    has_navmesh = navmesh.is_file() and navmesh.stat().st_size > 0
    if navmesh.is_file() and not has_navmesh:
        warnings.append((str(navmesh), "empty navmesh ignored"))
    has_sem = objects is not None
    split_dir = folder.parent
    config = None
    for base in (split_dir, split_dir.parent):
        cand = base / (CONFIG_ANNOTATED if has_sem else CONFIG_BASIS)
        if cand.is_file():
            config = cand
            break
    category, extra = None, {}
    rooms_json = folder / f"{sid}.rooms.json"
    if rooms_json.is_file():  # procedural scenes in this layout carry their room sidecar
        try:
            doc = json.loads(rooms_json.read_text())
            category = doc.get("preset")
            extra = {"floors": len(doc.get("floors", [])), "rooms_json": str(rooms_json)}
        except (OSError, json.JSONDecodeError) as e:
            warnings.append((str(rooms_json), f"unreadable sidecar ignored: {e}"))
    meta = {"source": "hm3d", "split": split, "index": int(index), "folder": str(folder),
            "glb_path": str(glb) if glb.is_file() else None, "basis_glb_path": str(basis) if basis.is_file() else None,
            "has_semantics": has_sem}
    if has_sem:
        meta["num_objects"] = len(objects)
        meta["regions"] = len({o.region_id for o in objects if o.region_id >= 0})
    meta.update(extra)
    scene = SceneDescription(
        scene_id=sid, mesh_path=glb if glb.is_file() else basis,
        semantic_txt_path=sem_txt if has_sem else None, semantic_mesh_path=sem_glb if has_sem else None,
        navmesh_path=navmesh if has_navmesh else None, scene_dataset_config=config, category=category,
        metadata=meta)
    return scene, warnings


def scan_split(root, split: str, semantic_only: bool = False, require_glb: bool = False) -> ScanReport:
    """Scan `<root>/<split>/` (see the module docstring). `semantic_only` keeps annotated scenes;
    `require_glb` skips scenes that only have the habitat `.basis.glb` (builtin backend)."""
    root = Path(root)
    split_dir = root / split
    if not split_dir.is_dir():
        raise HM3DError(f"{split_dir}: split folder not found")
    report = ScanReport(root, split)
    for folder in sorted(p for p in split_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
        try:
            scene, warns = load_scene_folder(folder, split)
        except HM3DError as e:
            report.skipped.append((str(folder), str(e)))
            continue
        report.warnings.extend(warns)
        if semantic_only and scene.semantic_txt_path is None:
            report.skipped.append((str(folder), "no semantic annotations (semantic_only=True)"))
            continue
        if require_glb and scene.metadata["glb_path"] is None:
            report.skipped.append((str(folder), f"only {scene.mesh_path.name} (basis) present; the builtin backend needs {scene.scene_id}.glb"))
            continue
        report.scenes.append(scene)
    return report


def discover(root, split: str = "train", semantic_only: bool = False, require_glb: bool = False) -> list[SceneDescription]:
    """Scenes of an HM3D split; skipped folders and warnings are logged (use `scan_split` for them)."""
    report = scan_split(root, split, semantic_only=semantic_only, require_glb=require_glb)
    log.info(report.summary())
    for path, reason in report.skipped:
        log.warning("skipped %s: %s", path, reason)
    for path, reason in report.warnings:
        log.warning("%s: %s", path, reason)
    return report.scenes


def hm3d_style_id(name: str) -> str:
    """An 11-character alphanumeric id derived from `name` (HM3D scene ids look like TEEsavR23oF)."""
    alphabet = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789"
    digest = hashlib.sha256(name.encode()).digest()
    return "".join(alphabet[b % len(alphabet)] for b in digest[:11])


def write_scene_folder(scene: SceneDescription, root, split: str, index: int, hm3d_id: Optional[str] = None) -> Path:
    """Copy a (procedural) scene into `<root>/<split>/<index:05d>-<id>/` with HM3D file names;
    returns the folder. The navmesh is copied when the scene has one."""
    sid = hm3d_id or hm3d_style_id(scene.scene_id)
    folder = Path(root) / split / f"{int(index):05d}-{sid}"
    folder.mkdir(parents=True, exist_ok=True)
    pairs = [(scene.mesh_path, f"{sid}.glb"), (scene.semantic_mesh_path, f"{sid}.semantic.glb"),
             (scene.semantic_txt_path, f"{sid}.semantic.txt"), (scene.navmesh_path, f"{sid}.basis.navmesh")]
    rooms = scene.metadata.get("rooms_json")
    if rooms:
        pairs.append((Path(rooms), f"{sid}.rooms.json"))
    for src, name in pairs:
        if src is not None:
            shutil.copyfile(src, folder / name)
    return folder
