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

log = logging.getLogger(__name__)

INSTALL_HINT = "conda install habitat-sim headless -c conda-forge -c aihabitat"
_COLOR_UUID, _DEPTH_UUID = "color", "depth"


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
    """What the sensors are configured with: a change of it needs a reconfigure."""
    return crop.render_width, crop.render_height, round(crop.hfov_deg, 9)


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
        self._crop: Optional[CenteredCrop] = None
        self._sim = self._hs.Simulator(self._make_config(None))
        self._ensure_navmesh()
        self._regions = None

    # ---- configuration ----
    def _make_config(self, crop: Optional[CenteredCrop]):
        hs = self._hs
        sim_cfg = hs.SimulatorConfiguration()
        sim_cfg.scene_id = str(Path(self.scene.mesh_path).resolve())
        sim_cfg.scene_dataset_config_file = str(self._dataset_config)
        sim_cfg.gpu_device_id = self._gpu_device_id
        sim_cfg.enable_physics = False
        sim_cfg.load_semantic_mesh = self.scene.semantic_mesh_path is not None
        sensors = []
        if crop is not None:
            for uuid, kind in ((_COLOR_UUID, hs.SensorType.COLOR), (_DEPTH_UUID, hs.SensorType.DEPTH)):
                spec = hs.CameraSensorSpec()
                spec.uuid = uuid
                spec.sensor_type = kind
                spec.sensor_subtype = hs.SensorSubType.PINHOLE
                spec.resolution = [crop.render_height, crop.render_width]
                spec.hfov = crop.hfov_deg
                spec.position = [0.0, 0.0, 0.0]  # the sensor is the agent: the pose is set on the agent
                spec.orientation = [0.0, 0.0, 0.0]
                sensors.append(spec)
        agent_cfg = hs.agent.AgentConfiguration()
        agent_cfg.height = self.nav.agent_height
        agent_cfg.radius = self.nav.agent_radius
        agent_cfg.sensor_specifications = sensors
        return hs.Configuration(sim_cfg, [agent_cfg])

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

    def sample_navigable(self, n: int, rng: np.random.Generator) -> np.ndarray:
        pf = self._sim.pathfinder
        pf.seed(int(rng.integers(0, 2**31 - 1)))  # habitat samples with its own generator
        pts = np.array([pf.get_random_navigable_point() for _ in range(int(n))], dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(pts)):
            raise SimulatorError(f"scene '{self.scene.scene_id}': the navmesh has no navigable area to sample")
        return pts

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
        if self._crop is None or _sensor_geometry(crop) != _sensor_geometry(self._crop):
            # Sensors are fixed at configuration time; a new camera geometry needs a reconfigure.
            self._sim.reconfigure(self._make_config(crop))
            self._ensure_navmesh()
        self._crop = crop
        position, rotation_xyzw = habitat_agent_pose(cam2world)
        state = self._hs.AgentState()
        state.position = position.astype(np.float32)
        # a list of [x, y, z, w] coefficients is what every habitat version converts itself
        state.rotation = rotation_xyzw.tolist()
        self._sim.get_agent(0).set_state(state, reset_sensors=True)
        obs = self._sim.get_sensor_observations()
        rgb = np.asarray(obs[_COLOR_UUID])[..., :3]
        depth = np.asarray(obs[_DEPTH_UUID], dtype=np.float32).reshape(crop.render_height, crop.render_width)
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
