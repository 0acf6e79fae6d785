"""The scene description passed between scene sources (procedural generator, HM3D reader) and
simulators (`datagen.sim.open_scene`). Torch-free."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional


@dataclass(frozen=True)
class SceneDescription:
    """Where a scene's files are. Mesh coordinates are the world frame (glTF Y-up, metres).

    scene_id: stable name (HM3D: the scene hash, e.g. "TEEsavR23oF"; procedural: "proc-<preset>-<seed>").
    mesh_path: textured glTF/GLB (HM3D "glb" release or procedural) or `.basis.glb` (habitat only).
    semantic_txt_path / semantic_mesh_path: HM3D-style `.semantic.txt` and per-object-coloured GLB.
    navmesh_path: habitat's Recast/Detour `.navmesh` (habitat backend only), None where absent.
    scene_dataset_config: habitat `*.scene_dataset_config.json`, None where absent.
    category: difficulty category (apartment / loft / multi-floor / house) when known.
    """

    scene_id: str
    mesh_path: Path
    semantic_txt_path: Optional[Path] = None
    semantic_mesh_path: Optional[Path] = None
    navmesh_path: Optional[Path] = None
    scene_dataset_config: Optional[Path] = None
    category: Optional[str] = None
    metadata: dict = field(default_factory=dict, compare=False, hash=False)
