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
- Sensors: one colour + depth pair per camera geometry, added to the agent on first use (see
  _PLACEHOLDER for why the simulator starts with a 1x1 pair).
- Navigation: habitat's navmesh, with the builtin grid's rules on top: unroofed islands are
  dropped, islands are told apart by island_radius (habitat 0.2.2 numbers none), floors are
  datagen.sim.floors over the kept area. Navmesh heights are Recast's, quantised to
  cell_height (points up to half of it above the floor).
- Rooms and collision geometry come from the scene files, as in the builtin backend.
"""
from __future__ import annotations

import json
import logging
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..scenes.base import SceneDescription
from .base import NavSettings, NoNavigableArea, Simulator, SimulatorError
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


@dataclass(frozen=True)
class _IslandSurvey:
    kept: set  # island_radius of each kept island
    main: float  # island_radius of the largest kept island
    points: np.ndarray  # (N, 3) uniform samples on the kept islands
    area_per_point: float  # m^2 each sample stands for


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
        self._regions_loaded = False
        self._floor_heights: Optional[np.ndarray] = None
        self._islands: Optional[_IslandSurvey] = None
        self._collision: Optional[tuple[np.ndarray, np.ndarray]] = None

    # ---- configuration ----
    def _make_config(self):
        hs = self._hs
        sim_cfg = hs.SimulatorConfiguration()
        sim_cfg.scene_id = str(Path(self.scene.mesh_path).resolve())
        sim_cfg.scene_dataset_config_file = str(self._dataset_config)
        sim_cfg.gpu_device_id = self._gpu_device_id
        sim_cfg.enable_physics = False
        sim_cfg.load_semantic_mesh = False  # rooms come from the semantic files (region_of)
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
        islands = self._island_survey()  # (draws from habitat's sampler with its own seed)
        keep = {islands.main} if main_island else islands.kept
        pf = self._sim.pathfinder
        pf.seed(int(rng.integers(0, 2**31 - 1)))  # habitat samples with its own generator
        kept: list[np.ndarray] = []
        for _ in range(1000):  # rejection sampling; the kept islands hold most of the area
            pts = self._random_points(max(int(n), 64))
            kept += [p for p in pts if pf.island_radius(self._vec(p)) in keep]
            if len(kept) >= n:
                return np.asarray(kept[:n], dtype=np.float64).reshape(-1, 3)
        raise SimulatorError(f"scene '{self.scene.scene_id}': could not sample {n} points on the kept islands")

    def _random_points(self, n: int) -> np.ndarray:
        """(n, 3) points from habitat's sampler (uniform over the navmesh area, Detour's rule)."""
        pf = self._sim.pathfinder
        pts = np.array([pf.get_random_navigable_point() for _ in range(n)], dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(pts)):
            raise NoNavigableArea(f"scene '{self.scene.scene_id}': the navmesh has no navigable area to sample")
        return pts

    def _island_survey(self) -> "_IslandSurvey":
        """Which navmesh islands count, the builtin grid's rule: islands mostly open to the sky
        (the top of a ceiling slab, ground outside the building) are dropped when some island is
        mostly roofed; the main island is the largest kept one.

        habitat 0.2.2's pathfinder numbers no islands but gives each one's radius (`island_radius`,
        the same for every point of an island), so islands are told apart by it. Areas and roofs
        are counted on uniform samples (one per cell_size^2, 2,000 to 20,000) from a fixed seed,
        so the answer is a property of the scene; a sample is roofed when a ray straight up from
        it hits the collision mesh."""
        if self._islands is None:
            pf = self._sim.pathfinder
            pf.seed(0)
            n = int(np.clip(pf.navigable_area / self.nav.cell_size**2, 2000, 20000))
            pts = self._random_points(n)
            radii = np.array([pf.island_radius(self._vec(p)) for p in pts])
            roofed = self._hits_above(pts)
            values, inverse = np.unique(radii, return_inverse=True)
            count = np.bincount(inverse, minlength=len(values))
            roofed_share = np.bincount(inverse, weights=roofed, minlength=len(values)) / count
            kept = roofed_share >= 0.5 if (roofed_share >= 0.5).any() else np.ones(len(values), bool)
            main = float(values[kept][np.argmax(count[kept])])
            in_kept = kept[inverse]
            self._islands = _IslandSurvey({float(v) for v in values[kept]}, main, pts[in_kept],
                                          float(pf.navigable_area) / n)
            if not kept.all():
                log.debug("scene '%s': dropped %d unroofed navmesh island(s)", self.scene.scene_id, int((~kept).sum()))
        return self._islands

    def _hits_above(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: a ray straight up from each point hits the scene geometry."""
        from embreex import mesh_construction, rtcore_scene

        vertices, faces = self.collision_mesh()
        scene = rtcore_scene.EmbreeScene()
        mesh_construction.TriangleMesh(scene, vertices, faces)
        origins = np.ascontiguousarray(points + [0.0, 0.05, 0.0], dtype=np.float32)
        up = np.ascontiguousarray(np.broadcast_to([0.0, 1.0, 0.0], origins.shape), dtype=np.float32)
        return np.asarray(scene.run(origins, up)) >= 0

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
        """datagen.sim.floors.floor_levels over the kept islands' area, from the island survey's
        uniform samples (each stands for navigable_area / n square metres)."""
        if self._floor_heights is None:
            survey = self._island_survey()
            self._floor_heights = floor_levels(survey.points[:, 1], survey.area_per_point, self.nav.agent_height)
        return self._floor_heights.copy()

    def collision_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The scene file's triangles (habitat keeps its render geometry on the GPU side)."""
        if self._collision is None:
            try:
                self._collision = load_scene_geometry(self.scene.mesh_path)
            except ValueError as exc:
                raise SimulatorError(f"scene '{self.scene.scene_id}': {exc}") from exc
        return self._collision

    # ---- rooms (from the scene's semantic files, as the builtin backend) ----
    def region_of(self, point: np.ndarray) -> int:
        """datagen.scenes.semantic.RegionLookup over the scene's .semantic.glb/.txt (the same
        answer as the builtin backend's; habitat's own semantic scene needs a dataset config with
        a semantic descriptor, which procedural scenes do not have); -1 without annotations."""
        if not self._regions_loaded:
            self._regions_loaded = True
            if self.scene.semantic_txt_path is not None and self.scene.semantic_mesh_path is not None:
                from ..scenes.semantic import RegionLookup

                self._regions = RegionLookup.from_scene(self.scene)
        if self._regions is None:
            return -1
        return int(self._regions.region_of(np.asarray(point, dtype=np.float64)))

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
