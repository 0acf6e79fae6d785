"""The habitat-sim backend: the Simulator interface over habitat-sim (>= 0.2.2 API). Torch-free.

Importing this module never needs habitat_sim; constructing `HabitatSimulator` does, and raises
SimulatorError with the install command where it is missing.

What it converts:
- Cameras: habitat's camera is OpenGL-like (y up, z back); poses here are OpenCV, so the agent
  is placed at cam2world @ diag(1, -1, -1, 1) with the sensor at the agent's origin.
- Intrinsics: habitat renders a centred pinhole with square pixels from `hfov`. Any K with
  fx == fy, no skew and a principal point on the half-pixel grid is honoured exactly by
  rendering a larger centred image and cropping it (datagen.sim.camera.centered_crop_for);
  other K are refused with a clear error rather than resampled.
- Scene frame: a bare .glb stage without a scene-dataset config is taken as Z-up by habitat
  0.2.x, so for scenes without one we write a minimal scene-dataset config whose stage
  defaults say Y-up / -Z front (glTF's frame, which is also ours), unlit.
- Devices: with no CUDA EGL device, any gpu_device_id other than -1 makes habitat exit the
  process, so the default is -1 unless an NVIDIA EGL device is visible.
"""
from __future__ import annotations

import json
import logging
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np

from ..scenes.base import SceneDescription
from .base import NavSettings, Simulator, SimulatorError
from .camera import CenteredCrop, centered_crop_for, check_pose, habitat_agent_pose
from .floors import floor_levels
from .scene_geometry import load_scene_geometry

log = logging.getLogger(__name__)

INSTALL_HINT = "conda install habitat-sim headless -c conda-forge -c aihabitat"


def _has_cuda_egl_device() -> bool:
    """An NVIDIA GPU whose EGL vendor library is installed (what habitat's GPU id needs)."""
    vendor_dirs = ["/usr/share/glvnd/egl_vendor.d", "/etc/glvnd/egl_vendor.d"]
    has_vendor = any(p.name.endswith("nvidia.json") for d in vendor_dirs if os.path.isdir(d) for p in Path(d).iterdir())
    return os.path.exists("/dev/nvidia0") and has_vendor


def _write_y_up_dataset_config(directory: Path) -> Path:
    """A scene-dataset config whose stage defaults are glTF's frame (Y up, -Z front), unlit."""
    config = {
        "stages": {
            "default_attributes": {
                "up": [0.0, 1.0, 0.0],
                "front": [0.0, 0.0, -1.0],
                "origin": [0.0, 0.0, 0.0],
                "units_to_meters": 1.0,
                "requires_lighting": False,
            }
        }
    }
    path = directory / "datagen_y_up.scene_dataset_config.json"
    path.write_text(json.dumps(config, indent=2))
    return path


def _sensor_geometry(crop: CenteredCrop) -> tuple:
    """What a sensor pair is configured with (size and field of view): one pair per geometry."""
    return crop.render_width, crop.render_height, round(crop.hfov_deg, 9)


# habitat-sim 0.2.2 decides at construction whether to create a renderer, load the scene's
# geometry and decode its textures (from whether any sensor exists, and of which type); without
# them it can neither render nor build a navmesh. So the simulator starts with a 1x1 colour and
# depth pair that is never drawn; the sensors of each real camera geometry are added to the agent
# when first asked for (a reconfigure on the same scene keeps the sensors it had).
_PLACEHOLDER = CenteredCrop(1, 1, 90.0, 0, 0, 1, 1)


class HabitatSimulator(Simulator):
    """habitat-sim behind the Simulator interface.

    gpu_device_id: None = -1 (CPU EGL, e.g. llvmpipe) unless a CUDA EGL device is visible.
    """

    def __init__(self, scene: SceneDescription, nav: NavSettings, gpu_device_id: Optional[int] = None):
        try:
            import habitat_sim
        except ImportError as exc:
            raise SimulatorError(f"the habitat backend needs habitat-sim ({exc}); install it with: {INSTALL_HINT}") from exc
        self._hs = habitat_sim
        self.scene = scene
        self.nav = nav
        mesh_path = Path(scene.mesh_path)
        if not mesh_path.is_file():
            raise SimulatorError(f"scene '{scene.scene_id}': {mesh_path}: mesh file not found")
        if gpu_device_id is None:
            gpu_device_id = 0 if _has_cuda_egl_device() else -1
        self._gpu_device_id = int(gpu_device_id)
        self._tmpdir = None
        if scene.scene_dataset_config is not None:
            self._dataset_config = Path(scene.scene_dataset_config)
        else:
            self._tmpdir = tempfile.TemporaryDirectory(prefix="datagen_habitat_")
            self._dataset_config = _write_y_up_dataset_config(Path(self._tmpdir.name))
        self._sensor_uuids: dict[tuple, tuple[str, str]] = {}  # geometry -> (colour, depth) uuids
        self._sim = self._hs.Simulator(self._make_config())
        self._ensure_navmesh()
        self._regions = None
        self._floor_heights: Optional[np.ndarray] = None
        self._main_radius: Optional[float] = None
        self._collision: Optional[tuple[np.ndarray, np.ndarray]] = None

    # ---- configuration ----
    def _make_config(self):
        hs = self._hs
        sim_cfg = hs.SimulatorConfiguration()
        sim_cfg.scene_id = str(Path(self.scene.mesh_path).resolve())
        sim_cfg.scene_dataset_config_file = str(self._dataset_config)
        sim_cfg.gpu_device_id = self._gpu_device_id
        sim_cfg.enable_physics = False
        sim_cfg.load_semantic_mesh = self.scene.semantic_mesh_path is not None
        agent_cfg = hs.agent.AgentConfiguration()
        agent_cfg.height = self.nav.agent_height
        agent_cfg.radius = self.nav.agent_radius
        agent_cfg.sensor_specifications = list(self._sensor_specs(_PLACEHOLDER, "placeholder"))
        return hs.Configuration(sim_cfg, [agent_cfg])

    def _sensor_specs(self, crop: CenteredCrop, name: str):
        """The colour and depth CameraSensorSpecs of one camera geometry, at the agent's origin
        (the pose is set on the agent)."""
        hs = self._hs
        for kind, sensor_type in (("color", hs.SensorType.COLOR), ("depth", hs.SensorType.DEPTH)):
            spec = hs.CameraSensorSpec()
            spec.uuid = f"{kind}_{name}"
            spec.sensor_type = sensor_type
            spec.sensor_subtype = hs.SensorSubType.PINHOLE
            spec.resolution = [crop.render_height, crop.render_width]
            spec.hfov = crop.hfov_deg
            spec.position = [0.0, 0.0, 0.0]
            spec.orientation = [0.0, 0.0, 0.0]
            yield spec

    def _sensors_for(self, crop: CenteredCrop) -> tuple[str, str]:
        """(colour uuid, depth uuid) of the sensors for this camera geometry, added on first use."""
        key = _sensor_geometry(crop)
        if key not in self._sensor_uuids:
            name = f"{len(self._sensor_uuids)}_{crop.render_width}x{crop.render_height}"
            specs = list(self._sensor_specs(crop, name))
            for spec in specs:
                self._sim.add_sensor(spec)
            self._sensor_uuids[key] = (specs[0].uuid, specs[1].uuid)
        return self._sensor_uuids[key]

    def _navmesh_settings(self):
        settings = self._hs.NavMeshSettings()
        settings.set_defaults()
        settings.agent_height = self.nav.agent_height
        settings.agent_radius = self.nav.agent_radius
        settings.agent_max_climb = self.nav.agent_max_climb
        settings.agent_max_slope = self.nav.agent_max_slope
        settings.cell_size = self.nav.cell_size
        settings.cell_height = self.nav.cell_height
        return settings

    def _ensure_navmesh(self) -> None:
        pf = self._sim.pathfinder
        if pf.is_loaded:
            return
        navmesh = self.scene.navmesh_path
        if navmesh is not None and Path(navmesh).is_file():
            if not pf.load_nav_mesh(str(navmesh)):
                raise SimulatorError(f"scene '{self.scene.scene_id}': {navmesh}: habitat cannot load this navmesh")
            log.info("scene '%s': loaded navmesh %s (its baked agent settings apply)", self.scene.scene_id, navmesh)
            return
        settings = self._navmesh_settings()
        try:  # habitat-sim 0.2.x
            ok = self._sim.recompute_navmesh(pf, settings, include_static_objects=False)
        except TypeError:  # >= 0.3: include_static_objects moved into NavMeshSettings
            settings.include_static_objects = False
            ok = self._sim.recompute_navmesh(pf, settings)
        if not ok or not pf.is_loaded:
            raise SimulatorError(f"scene '{self.scene.scene_id}': habitat could not build a navmesh from {self.scene.mesh_path}")

    # ---- navigation ----
    @staticmethod
    def _vec(p) -> np.ndarray:
        return np.asarray(p, dtype=np.float32).reshape(3)

    def sample_navigable(self, n: int, rng: np.random.Generator, main_island: bool = False) -> np.ndarray:
        radius = self._main_island_radius() if main_island else None  # (reseeds habitat's sampler)
        pf = self._sim.pathfinder
        pf.seed(int(rng.integers(0, 2**31 - 1)))  # habitat samples with its own generator
        if radius is None:
            return self._random_points(int(n))
        kept: list[np.ndarray] = []
        for _ in range(1000):  # rejection sampling; the main island holds the largest share
            pts = self._random_points(max(int(n), 64))
            kept += [p for p in pts if pf.island_radius(self._vec(p)) == radius]
            if len(kept) >= n:
                return np.asarray(kept[:n], dtype=np.float64).reshape(-1, 3)
        raise SimulatorError(f"scene '{self.scene.scene_id}': could not sample {n} points on the main island")

    def _random_points(self, n: int) -> np.ndarray:
        """(n, 3) points from habitat's sampler (uniform over the navmesh area, Detour's rule)."""
        pf = self._sim.pathfinder
        pts = np.array([pf.get_random_navigable_point() for _ in range(n)], dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(pts)):
            raise SimulatorError(f"scene '{self.scene.scene_id}': the navmesh has no navigable area to sample")
        return pts

    def _main_island_radius(self) -> float:
        """island_radius of the largest island by area. habitat 0.2.2's pathfinder numbers no
        islands but gives each one's radius (`island_radius`, the same for every point of an
        island), so islands are told apart by it; their areas are counted from 2000 uniform
        samples drawn from a fixed seed (the answer is a property of the scene)."""
        if self._main_radius is None:
            pf = self._sim.pathfinder
            pf.seed(0)
            radii = np.array([pf.island_radius(self._vec(p)) for p in self._random_points(2000)])
            values, counts = np.unique(radii, return_counts=True)
            self._main_radius = float(values[np.argmax(counts)])
        return self._main_radius

    def snap(self, point: np.ndarray) -> np.ndarray:
        return np.asarray(self._sim.pathfinder.snap_point(self._vec(point)), dtype=np.float64)

    def is_navigable(self, point: np.ndarray) -> bool:
        return bool(self._sim.pathfinder.is_navigable(self._vec(point)))

    def _find_path(self, a, b):
        path = self._hs.ShortestPath()
        path.requested_start = self._vec(a)
        path.requested_end = self._vec(b)
        found = self._sim.pathfinder.find_path(path)
        return found, path

    def geodesic_distance(self, a: np.ndarray, b: np.ndarray) -> float:
        found, path = self._find_path(a, b)
        d = float(path.geodesic_distance)
        return d if found and math.isfinite(d) else math.inf

    def shortest_path(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        found, path = self._find_path(a, b)
        if not found or len(path.points) == 0:
            return np.zeros((0, 3))
        return np.asarray(path.points, dtype=np.float64).reshape(-1, 3)

    def floor_height(self, point: np.ndarray) -> float:
        return float(self.snap(point)[1])

    def floor_heights(self) -> np.ndarray:
        """datagen.sim.floors.floor_levels over the navmesh: points spread uniformly over its
        triangles (one per cell_size^2 of horizontal area, as the builtin grid's cells, from a
        fixed seed, so the floors are a property of the scene alone)."""
        if self._floor_heights is None:
            tri = self._navmesh_triangles()
            e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
            horizontal = 0.5 * np.abs(e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2])  # area projected on XZ
            total = float(horizontal.sum())
            if total <= 0:
                self._floor_heights = np.zeros(0)
                return self._floor_heights.copy()
            n = int(np.clip(total / self.nav.cell_size**2, 1000, 200_000))
            rng = np.random.default_rng(0)
            pick = rng.choice(len(tri), size=n, p=horizontal / total)
            a, b = rng.random(n), rng.random(n)
            flip = a + b > 1
            a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
            y = tri[pick, 0, 1] + a * e1[pick, 1] + b * e2[pick, 1]
            self._floor_heights = floor_levels(y, total / n, self.nav.agent_height)
        return self._floor_heights.copy()

    def _navmesh_triangles(self) -> np.ndarray:
        """(T, 3, 3) triangles of habitat's navmesh (its polygons triangulated)."""
        pf = self._sim.pathfinder
        verts = np.asarray(pf.build_navmesh_vertices(), dtype=np.float64).reshape(-1, 3)
        idx = np.asarray(pf.build_navmesh_vertex_indices(), dtype=np.int64).reshape(-1, 3)
        return verts[idx]

    def collision_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The scene file's triangles (habitat keeps its render geometry on the GPU side)."""
        if self._collision is None:
            try:
                self._collision = load_scene_geometry(self.scene.mesh_path)
            except ValueError as exc:
                raise SimulatorError(f"scene '{self.scene.scene_id}': {exc}") from exc
        return self._collision

    # ---- rooms (from habitat's semantic scene) ----
    def _region_index(self):
        """(object centres (N, 3), their region ids (N,)) from the semantic scene, built once."""
        if self._regions is None:
            centres, ids = [], []
            semantic = getattr(self._sim, "semantic_scene", None)
            for obj in (getattr(semantic, "objects", None) or []):
                region = getattr(obj, "region", None) if obj is not None else None
                if region is None:
                    continue
                m = re.search(r"(\d+)$", str(region.id))
                if m is None:
                    continue
                centres.append(np.asarray(obj.aabb.center, dtype=np.float64))
                ids.append(int(m.group(1)))
            self._regions = (np.array(centres).reshape(-1, 3), np.array(ids, dtype=np.int64))
        return self._regions

    def region_of(self, point: np.ndarray) -> int:
        """Region of the nearest annotated object on the same floor (|dy| < 1.5 m), as HM3D has
        objects labelled with rooms but no room outlines; -1 without annotations."""
        centres, ids = self._region_index()
        if len(ids) == 0:
            return -1
        p = np.asarray(point, dtype=np.float64)
        same_floor = np.abs(centres[:, 1] - p[1]) < 1.5
        if not same_floor.any():
            return -1
        d = np.linalg.norm((centres[same_floor] - p)[:, [0, 2]], axis=1)
        return int(ids[same_floor][np.argmin(d)])

    # ---- rendering ----
    def render(self, K: np.ndarray, width: int, height: int, cam2world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        try:
            crop = centered_crop_for(K, width, height)
            cam2world = check_pose(cam2world)
        except ValueError as exc:
            raise SimulatorError(f"render: {exc}") from exc
        colour_uuid, depth_uuid = self._sensors_for(crop)
        position, rotation_xyzw = habitat_agent_pose(cam2world)
        state = self._hs.AgentState()
        state.position = position.astype(np.float32)
        # a list of [x, y, z, w] coefficients is what every habitat version converts itself
        state.rotation = rotation_xyzw.tolist()
        self._sim.get_agent(0).set_state(state, reset_sensors=True)
        # Draw only this geometry's two sensors: get_sensor_observations would draw every sensor
        # of the agent (each draw is a full pass over the scene's triangles).
        sensors = self._sim._sensors  # the default agent's {uuid: Sensor}
        observations = []
        for uuid in (colour_uuid, depth_uuid):
            sensors[uuid].draw_observation()
            observations.append(sensors[uuid].get_observation())
        rgb = np.asarray(observations[0])[..., :3]
        depth = np.asarray(observations[1], dtype=np.float32).reshape(crop.render_height, crop.render_width)
        rgb, depth = crop.crop(rgb), crop.crop(depth)
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        return np.ascontiguousarray(rgb, dtype=np.uint8), np.ascontiguousarray(depth)

    def close(self) -> None:
        sim = getattr(self, "_sim", None)
        if sim is not None:
            sim.close()
            self._sim = None
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None
