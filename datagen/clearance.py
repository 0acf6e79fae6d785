"""Distance from a camera centre to the nearest scene geometry, by Embree rays. Torch-free.

Rays are cast from the point in a few hundred directions spread evenly over the sphere (a
Fibonacci lattice); the nearest hit, times cos(largest angular gap of the lattice), is a lower
bound of the distance to any plane, so a pose accepted at `min_clearance_m` is at least that far
from walls, floors and ceilings. A point is reported as inside geometry (clearance 0) when most
rays hit triangles from their back side (closed furniture, wall slabs, the outside of a
building).

The geometry is the simulator's collision mesh (`Simulator.collision_mesh`: the builtin's render
mesh, the scene file's triangles for habitat).
"""
from __future__ import annotations

import numpy as np


def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.cos(phi), np.sin(theta) * np.sin(phi)], axis=1)


def _covering_cos(dirs: np.ndarray, rng_seed: int = 0) -> float:
    """cos of the largest angle between any direction and its nearest lattice direction
    (estimated from dense random probes, then padded by 10 % for safety)."""
    probes = np.random.default_rng(rng_seed).standard_normal((20000, 3))
    probes /= np.linalg.norm(probes, axis=1, keepdims=True)
    worst = np.arccos(np.clip((probes @ dirs.T).max(axis=1).min(), -1, 1))
    return float(np.cos(min(1.1 * worst, np.pi / 2)))


class ClearanceChecker:
    """clearance(point) -> metres to the nearest geometry (lower bound); 0 when inside."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, num_directions: int = 256, inside_fraction: float = 0.5):
        from embreex import mesh_construction, rtcore_scene

        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)
        tri = self.vertices[self.faces].astype(np.float64)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
        self.dirs = fibonacci_directions(num_directions).astype(np.float32)
        self.cos_gap = _covering_cos(self.dirs.astype(np.float64))
        self.inside_fraction = inside_fraction
        self._scene = rtcore_scene.EmbreeScene()
        self._geometry = mesh_construction.TriangleMesh(self._scene, self.vertices, self.faces)
        self._origins = np.empty((num_directions, 3), np.float32)

    @classmethod
    def for_simulator(cls, sim) -> "ClearanceChecker":
        return cls(*sim.collision_mesh())

    def clearance(self, point: np.ndarray) -> float:
        self._origins[:] = np.asarray(point, np.float32)
        hit = self._scene.run(self._origins, self.dirs, output=1)
        prim = hit["primID"]
        ok = prim >= 0
        if not ok.any():
            return float("inf")
        back = (self.face_normals[prim[ok]] * self.dirs[ok]).sum(axis=1) > 0
        if back.mean() > self.inside_fraction:
            return 0.0
        return float(hit["tfar"][ok].min()) * self.cos_gap

    __call__ = clearance
