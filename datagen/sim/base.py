"""The simulator interface and its factory. Torch-free.

Every backend answers the same questions about one scene: where can an agent stand
(navigability, the main island), how to walk from a to b (geodesic shortest paths), which floor
and room a point is in (one floor rule for all: datagen.sim.floors), what geometry a camera
must keep clear of, and what a pinhole camera sees (RGB + z-depth). Callers use only this
interface, never a backend's internals. Poses are camera-to-world 4x4 in OpenCV axes, world
frame Y-up, metres.
"""
from __future__ import annotations

import abc
import dataclasses
import importlib
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..scenes.base import SceneDescription
from .floors import floor_index


class SimulatorError(RuntimeError):
    """A scene that cannot be opened or a request a backend cannot honour."""


class NoNavigableArea(SimulatorError):
    """The scene has no navigable floor for the agent: a property of the scene itself (a
    generator skips it for good instead of retrying)."""


@dataclass(frozen=True)
class NavSettings:
    """Navigation settings, named as habitat-sim's NavMeshSettings."""

    agent_height: float = 1.5
    agent_radius: float = 0.1
    agent_max_climb: float = 0.2
    agent_max_slope: float = 45.0  # degrees
    cell_size: float = 0.05
    cell_height: float = 0.2


class Simulator(abc.ABC):
    """One open scene. Use as a context manager or call `close()`."""

    scene: SceneDescription
    nav: NavSettings

    @abc.abstractmethod
    def sample_navigable(self, n: int, rng: np.random.Generator, main_island: bool = False) -> np.ndarray:
        """(n, 3) random navigable points (on the floor, world frame), uniform over the navigable
        area; with `main_island`, only on its largest connected part (furniture tops and other
        small islands reach nothing, so start/goal sampling draws from the main island)."""

    @abc.abstractmethod
    def snap(self, point: np.ndarray) -> np.ndarray:
        """Nearest navigable point (3,) to `point`."""

    @abc.abstractmethod
    def is_navigable(self, point: np.ndarray) -> bool:
        """Whether an agent can stand at `point` (a floor point)."""

    @abc.abstractmethod
    def geodesic_distance(self, a: np.ndarray, b: np.ndarray) -> float:
        """Shortest walkable distance in metres; inf where b is unreachable from a."""

    @abc.abstractmethod
    def shortest_path(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(M, 3) waypoints from a to b (metres, world frame); empty (0, 3) if unreachable."""

    @abc.abstractmethod
    def floor_height(self, point: np.ndarray) -> float:
        """Height (world y) of the walkable floor under `point`."""

    @abc.abstractmethod
    def floor_heights(self) -> np.ndarray:
        """Heights (world y, ascending) of the scene's floors: datagen.sim.floors.floor_levels over
        the navigable area with separation agent_height."""

    def floor_index(self, point: np.ndarray) -> int:
        """Index into floor_heights() of the floor under `point`: the level nearest to
        floor_height(point) (datagen.sim.floors.floor_index)."""
        return int(floor_index(self.floor_height(point), self.floor_heights()))

    @abc.abstractmethod
    def collision_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The scene's geometry as (vertices (V, 3) float32 world frame, faces (F, 3) int32), what
        a camera must keep clear of (datagen.clearance)."""

    @abc.abstractmethod
    def region_of(self, point: np.ndarray) -> int:
        """Region (room) id of `point` from the semantic annotations; -1 where unknown."""

    @abc.abstractmethod
    def render(self, K: np.ndarray, width: int, height: int, cam2world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 (H, W, 3) and z-depth float32 (H, W) in metres, 0 where nothing was hit."""

    def close(self) -> None:
        """Release the backend's resources."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_BACKENDS = {
    "builtin": "datagen.sim.builtin:BuiltinSimulator",
    "habitat": "datagen.sim.habitat:HabitatSimulator",
}


def open_scene(scene: SceneDescription, backend: str = "builtin", backend_options: Optional[dict] = None,
               **nav_settings) -> Simulator:
    """Open `scene` with a backend. `nav_settings` are NavSettings fields (habitat's names).

    backend_options: keyword arguments for the backend's constructor, e.g.
    {"render_threads": 2} (builtin) or {"gpu_device_id": 0} (habitat).
    """
    if backend not in _BACKENDS:
        raise SimulatorError(f"unknown simulator backend '{backend}'; choose one of {sorted(_BACKENDS)}")
    fields = {f.name for f in dataclasses.fields(NavSettings)}
    unknown = sorted(set(nav_settings) - fields)
    if unknown:
        raise SimulatorError(f"unknown navigation setting(s) {unknown}; valid: {sorted(fields)}")
    module_name, cls_name = _BACKENDS[backend].split(":")
    cls = getattr(importlib.import_module(module_name), cls_name)
    return cls(scene, NavSettings(**nav_settings), **(backend_options or {}))
