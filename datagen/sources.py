"""The scene list of a run, and turning one entry into a SceneDescription. Torch-free.

procedural: entry i is preset presets[i % len(presets)] with generator seed scenes.seed + i,
generated on first use into `<cache_dir>/<key>/` (default cache_dir: `<out>/scenes`). A
`description.json` written last marks a complete scene folder (its paths relative to the
folder, so a moved or copied dataset keeps its cache); reruns reuse it and a folder
without it (an interrupted generation) is regenerated. A cached scene made by another generator
version or with other `scenes.params` is refused with an error naming its folder (it is not
regenerated silently: sequences already written from it would no longer match their scene).
hm3d: every `NNNNN-<sceneId>` folder of `<root>/<split>/`, sorted by scene id, optionally only
those with semantic annotations (and, for the builtin renderer, a textured `.glb`). A folder whose
files are missing or corrupt keeps its place in the list as an entry with a `problem` (its
sequences are recorded as skipped with that reason and retried by a rerun), so fixing a scene
later never renumbers the sequences of the others.
The list (and so every sequence's global index) depends only on the config and the folder
names, never on which scenes happen to be readable or on which array-job shard or worker
handles a scene.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Optional

from slamformer.core.config import ConfigError
from slamformer.core.io import atomic_write_json

from .config import DatagenConfig
from .scenes.base import SceneDescription

log = logging.getLogger(__name__)

DESCRIPTION = "description.json"
_PATH_FIELDS = ("mesh_path", "semantic_txt_path", "semantic_mesh_path", "navmesh_path", "scene_dataset_config")
_METADATA_PATHS = ("rooms_json", "preview", "glb_path", "basis_glb_path")  # files named in `metadata`


@dataclass(frozen=True)
class SceneEntry:
    """One scene of the run's list. key: the stable name used in sequence ids."""

    index: int
    key: str
    preset: Optional[str] = None  # procedural
    seed: Optional[int] = None  # procedural
    description: Optional[SceneDescription] = None  # hm3d (already on disk)
    problem: Optional[str] = None  # why the scene's files cannot be read (hm3d), None when usable


def list_scenes(cfg: DatagenConfig) -> list[SceneEntry]:
    sc = cfg.scenes
    if sc.source == "procedural":
        entries = [SceneEntry(i, f"proc-{sc.presets[i % len(sc.presets)]}-{sc.seed + i}",
                              preset=sc.presets[i % len(sc.presets)], seed=sc.seed + i) for i in range(sc.count)]
    elif sc.source == "hm3d":
        found = sorted(_hm3d_scenes(cfg), key=lambda e: e.key)
        entries = [dataclasses.replace(e, index=i) for i, e in enumerate(found)]
    else:
        raise ValueError(f"config key 'scenes.source': unknown source '{sc.source}'")
    if sc.limit > 0:
        entries = entries[:sc.limit]
    return entries


def _hm3d_scenes(cfg: DatagenConfig) -> list[SceneEntry]:
    """One entry per scene folder (index not yet set); unreadable ones carry their problem."""
    from .scenes.hm3d import SCENE_DIR_RE, HM3DError, load_scene_folder

    sc = cfg.scenes
    split_dir = Path(sc.root) / sc.split
    if not split_dir.is_dir():
        raise ConfigError(f"config keys 'scenes.root' / 'scenes.split': {split_dir} is not a folder")
    entries = []
    for folder in sorted(p for p in split_dir.iterdir() if p.is_dir()):
        m = SCENE_DIR_RE.match(folder.name)
        if not m:
            continue  # not a scene folder (README, configs)
        try:
            desc, warnings = load_scene_folder(folder, sc.split)
        except HM3DError as exc:
            log.warning("scene %s cannot be read: %s", folder, exc)
            entries.append(SceneEntry(-1, m.group(2), problem=str(exc)))
            continue
        for path, why in warnings:
            log.warning("%s: %s", path, why)
        # filters chosen by the config (which files the scene has), not read failures
        if sc.semantic_only and desc.semantic_txt_path is None:
            continue
        if cfg.sim.backend == "builtin" and desc.metadata.get("glb_path") is None:
            log.info("%s: only a .basis.glb; the builtin renderer needs the textured .glb", folder)
            continue
        entries.append(SceneEntry(-1, desc.scene_id, description=desc))
    return entries


def cache_dir(cfg: DatagenConfig) -> Path:
    return Path(cfg.scenes.cache_dir) if cfg.scenes.cache_dir else Path(cfg.out) / "scenes"


def _relative(value, folder: Path) -> str:
    """A path as stored in description.json: relative to the scene folder when inside it, so
    the cache (inside a dataset by default) still works after the dataset is moved or copied."""
    p = Path(value).resolve()
    try:
        return str(p.relative_to(folder.resolve()))
    except ValueError:
        return str(p)  # outside the folder (a scene read in place): where it is


def _resolved(value, folder: Path) -> Path:
    """A stored path, read back. Relative: inside `folder`. Absolute (written before paths were
    stored relative): the folder's own file of that name where it has one (the scene was moved
    or copied with its dataset, and the old place may be gone or hold another copy), else as it is."""
    p = Path(value)
    if not p.is_absolute():
        return folder / p
    return folder / p.name if (folder / p.name).is_file() else p


def _save_description(desc: SceneDescription, folder: Path) -> None:
    d = {}
    for f in fields(SceneDescription):
        v = getattr(desc, f.name)
        if f.name in _PATH_FIELDS and v is not None:
            v = _relative(v, folder)
        d[f.name] = v
    try:
        json.dumps(d["metadata"])
    except TypeError:
        d["metadata"] = {}
    d["metadata"] = {k: (_relative(v, folder) if k in _METADATA_PATHS and v else v) for k, v in d["metadata"].items()}
    atomic_write_json(folder / DESCRIPTION, d)


def load_description(folder: Path) -> SceneDescription:
    path = folder / DESCRIPTION
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: unreadable scene description: {exc}") from None
    for k in _PATH_FIELDS:
        if d.get(k) is not None:
            d[k] = _resolved(d[k], folder)
    meta = d.get("metadata")
    if isinstance(meta, dict):  # the readers expect strings here, as the generator returns them
        d["metadata"] = {k: (str(_resolved(v, folder)) if k in _METADATA_PATHS and v else v) for k, v in meta.items()}
    known = {f.name for f in fields(SceneDescription)}
    return SceneDescription(**{k: v for k, v in d.items() if k in known})


def materialize(entry: SceneEntry, cfg: DatagenConfig) -> SceneDescription:
    """The scene's description, generating a procedural scene first if it is not cached."""
    if entry.description is not None:
        return entry.description
    folder = cache_dir(cfg) / entry.key
    params = dict(cfg.scenes.params)
    if (folder / DESCRIPTION).is_file():
        desc = load_description(folder)
        _check_cached(desc, folder, params)
        return desc
    if folder.exists():  # an interrupted generation: start again
        shutil.rmtree(folder)
    from .scenes.procedural import generate

    # the generator writes <dir>/<scene_id>/ with scene_id "proc-<preset>-<seed>" == entry.key
    desc = generate(entry.seed, folder.parent, preset=entry.preset, **{"scene_id": entry.key, **params})
    desc.metadata["requested_params"] = params
    _save_description(desc, folder)
    return desc


def _check_cached(desc: SceneDescription, folder: Path, params: dict) -> None:
    """ValueError when the cached scene is not what this code and config would generate."""
    from .scenes.procedural import GENERATOR_VERSION, SceneGenerationError, load_rooms

    try:
        rooms = load_rooms(desc) or {}
    except SceneGenerationError as exc:
        # a cached file that cannot be read is damage to the cache, not a property of the scene:
        # ValueError makes it "unavailable" (retried, exit 1), never a final skip
        raise ValueError(f"{folder}: cached scene unreadable ({exc}); remove the folder to generate it again") from None
    version = str(rooms.get("generator_version", "unknown"))
    remedy = ("remove the folder (sequences generated from it will no longer match their scene) or set "
              "scenes.cache_dir to a new folder")
    if version != GENERATOR_VERSION:
        raise ValueError(f"{folder}: cached scene made by procedural generator version {version}, this code "
                         f"makes version {GENERATOR_VERSION}; {remedy}")
    cached = desc.metadata.get("requested_params")
    if cached is not None and cached != json.loads(json.dumps(params)):  # as stored: tuples are lists
        raise ValueError(f"{folder}: cached scene generated with scenes.params {cached}, the config asks for "
                         f"{params}; {remedy}")
