"""The builtin simulator backend: pip-only, CPU. Torch-free.

Loads the scene's textured glTF/GLB with trimesh (HM3D "glb" release or a procedural scene),
renders unlit textured RGB and exact z-depth by Embree ray casting (datagen.sim.raycast), and
answers navigation queries from a walkable-cell grid built from the same mesh
(datagen.sim.navigation.NavGrid, built lazily on the first navigation query because rendering
alone does not need it). Rooms come from the HM3D-style semantic annotations when the scene has
them (datagen.scenes.semantic.RegionLookup), else -1.
"""
from __future__ import annotations

import logging
from typing import Optional

import numpy as np

from ..scenes.base import SceneDescription
from .base import NavSettings, NoNavigableArea, Simulator, SimulatorError
from .raycast import RayCaster
from .render_mesh import RenderMesh, load_render_mesh

log = logging.getLogger(__name__)


class BuiltinSimulator(Simulator):
    """Embree ray-casting renderer + grid navigation over one scene mesh.

    render_threads: row bands rendered in parallel per frame; for throughput prefer several
    single-threaded processes (one simulator each).
    """

    def __init__(self, scene: SceneDescription, nav: NavSettings, render_threads: int = 1):
        self.scene = scene
        self.nav = nav
        try:
            self.mesh: RenderMesh = load_render_mesh(scene.mesh_path)
        except ValueError as exc:
            raise SimulatorError(f"scene '{scene.scene_id}': {exc}") from exc
        self._caster: Optional[RayCaster] = RayCaster(self.mesh, threads=render_threads)
        self._navgrid = None
        self._regions = None
        self._regions_loaded = False

    # ---- navigation (delegated to the NavGrid, built on first use) ----
    @property
    def navgrid(self):
        if self._navgrid is None:
            try:
                from .navigation import NavGrid
            except ImportError as exc:
                raise SimulatorError(f"builtin navigation is unavailable: {exc}") from exc
            self._navgrid = NavGrid.from_mesh(self.mesh.to_trimesh(), self.nav)
        return self._navgrid

    def sample_navigable(self, n: int, rng: np.random.Generator, main_island: bool = False) -> np.ndarray:
        grid = self.navgrid
        if grid.num_islands == 0:
            raise NoNavigableArea(f"scene '{self.scene.scene_id}': no navigable area to sample")
        return grid.sample_navigable(n, rng, island_index=0 if main_island else -1)  # island 0 is the largest

    def snap(self, point: np.ndarray) -> np.ndarray:
        return self.navgrid.snap(np.asarray(point, dtype=np.float64))

    def is_navigable(self, point: np.ndarray) -> bool:
        return bool(self.navgrid.is_navigable(np.asarray(point, dtype=np.float64)))

    def geodesic_distance(self, a: np.ndarray, b: np.ndarray) -> float:
        return float(self.navgrid.geodesic_distance(np.asarray(a, np.float64), np.asarray(b, np.float64)))

    def shortest_path(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return self.navgrid.shortest_path(np.asarray(a, np.float64), np.asarray(b, np.float64))

    def floor_height(self, point: np.ndarray) -> float:
        return float(self.navgrid.floor_height(np.asarray(point, dtype=np.float64)))

    def floor_heights(self) -> np.ndarray:
        return np.asarray(self.navgrid.floor_heights, dtype=np.float64).copy()

    def collision_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        return self.mesh.vertices, self.mesh.faces

    # ---- rooms ----
    def _region_lookup(self):
        if not self._regions_loaded:
            self._regions_loaded = True
            if self.scene.semantic_txt_path is not None and self.scene.semantic_mesh_path is not None:
                from ..scenes.semantic import RegionLookup

                self._regions = RegionLookup.from_scene(self.scene)
        return self._regions

    def region_of(self, point: np.ndarray) -> int:
        lookup = self._region_lookup()
        if lookup is None:
            return -1
        return int(lookup.region_of(np.asarray(point, dtype=np.float64)))

    # ---- rendering ----
    def render(self, K: np.ndarray, width: int, height: int, cam2world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._caster is None:
            raise SimulatorError(f"scene '{self.scene.scene_id}': simulator is closed")
        try:
            return self._caster.render(K, width, height, cam2world)
        except ValueError as exc:
            raise SimulatorError(f"render: {exc}") from exc

    def close(self) -> None:
        if self._caster is not None:
            self._caster.close()
            self._caster = None
        self._navgrid = None
