"""A scene file's triangles alone (world frame), for backends that keep no mesh of their own in
memory (habitat). Imports numpy and trimesh; never a backend, never torch.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def load_scene_geometry(path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float32, faces (F, 3) int32) of every node of a glTF/GLB scene, node
    transforms applied. Materials are skipped: decoding textures is wasted work here, and HM3D's
    `.basis.glb` textures cannot be decoded outside habitat at all. ValueError names the file."""
    import trimesh

    path = Path(path)
    try:
        scene = trimesh.load(str(path), force="scene", skip_materials=True)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ValueError(f"{path}: cannot read the scene geometry: {exc}") from exc
    meshes = [g for g in scene.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not meshes:
        raise ValueError(f"{path}: no triangles")
    mesh = trimesh.util.concatenate(meshes)  # world-frame geometry of every node
    return np.ascontiguousarray(mesh.vertices, np.float32), np.ascontiguousarray(mesh.faces, np.int32)
