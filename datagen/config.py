"""The schema of a data-generation run (`python -m datagen generate --config ...`). Torch-free.

Every field a YAML file under `configs/datagen/` may set, with its default. Loaded through
`slamformer.core.config.load_config(DatagenConfig, path, overrides)`, so unknown keys and wrong
types are errors naming the key. How the run is executed (workers, array-job index) is not part
of the config: it must not change what is generated.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from slamformer.core.config import MISSING


@dataclass
class ScenesConfig:
    """Where scenes come from.

    source: "procedural" (generated here by datagen.scenes.procedural) or "hm3d" (an HM3D root).
    procedural: scene i uses preset presets[i % len(presets)] and generator seed seed + i;
      params are extra keyword arguments for the generator. The generated files are cached in
      cache_dir (default <out>/scenes) and reused by reruns.
    hm3d: root is the folder holding the HM3D release, split "train" | "val" | ...;
      semantic_only keeps scenes with semantic annotations (the paper's 216-scene subset).
    limit: use only the first `limit` scenes of the (sorted) list; 0 = all.
    Generated data is metric (the manifest's `metric: true`) for both sources, by decision: HM3D
    meshes are in metres (glTF) and depth and poses are rendered from them, so nothing makes the
    scale uncertain. The published loader marks HM3D `not metric`, but there `is_metric` only
    feeds a log line (reference/OFFICIAL_TRAINING.md 2.6, mytrain.py:525) and its HM3D frames
    were the authors' own renders; a training config can still override it per source
    (training.data: `metric`).
    """

    source: str = "procedural"
    count: int = 2
    presets: List[str] = field(default_factory=lambda: ["apartment", "loft"])
    seed: int = 0
    params: Dict[str, Any] = field(default_factory=dict)
    cache_dir: Optional[str] = None
    root: Optional[str] = None
    split: str = "train"
    semantic_only: bool = True
    limit: int = 0


@dataclass
class SimConfig:
    """Simulator backend and navigation settings (habitat-sim's NavMeshSettings names)."""

    backend: str = "builtin"
    agent_height: float = 1.5
    agent_radius: float = 0.18
    agent_max_climb: float = 0.2
    agent_max_slope: float = 45.0
    cell_size: float = 0.05
    cell_height: float = 0.2
    render_threads: int = 1  # row bands per frame; prefer --workers processes for throughput


@dataclass
class StartGoalConfig:
    """Start/goal sampling (the paper: shortest-path distance of at least 10 m).

    candidates: navigable points drawn per scene (only those inside a known region are kept);
    max_tries: geodesic-distance queries before giving up on a trajectory;
    max_geodesic_m: 0 = no upper bound (an upper bound keeps small configs small);
    require_floor_change: start and goal on different floors (scenes without several floors
    then cannot give a pair and are skipped with that reason);
    floor_change_fraction: otherwise, this share of each multi-floor scene's trajectories must
    change floor (trajectory k does when floor((k + 1) f) > floor(k f): exact and deterministic).
    min_regions > 0 (datagen.route): after the pair's path, further goals are chained on (up to
    max_extra_goals legs, each leg_min_geodesic_m to leg_max_geodesic_m, to a region not yet
    visited, on any floor) until the route has visited min_regions regions; 0 = one pair.
    """

    min_geodesic_m: float = 10.0
    max_geodesic_m: float = 0.0
    require_different_regions: bool = True
    require_floor_change: bool = False
    floor_change_fraction: float = 0.0
    candidates: int = 400
    max_tries: int = 200
    min_regions: int = 0
    max_extra_goals: int = 3
    leg_min_geodesic_m: float = 3.0
    leg_max_geodesic_m: float = 10.0


@dataclass
class TrajectoryConfig:
    """Planned path -> dense camera poses -> keyframes.

    step_m: arc-length spacing of the dense poses. camera_height_m above the floor, plus smooth
    noise of std height_jitter_m varying over height_jitter_length_m of path. Heading looks at
    the path lookahead_m ahead, smoothed over heading_smoothing_m, limited to max_yaw_deg_per_m
    of path; pitch_deg is the base tilt (negative = down) plus pitch_jitter_deg smooth noise,
    and on stairs stair_pitch_gain times the slope angle. Look-around: on average every
    look_around_every_m metres (0 = never) the camera stops and sweeps its heading by up to
    look_around_yaw_deg and back, look_around_step_deg per dense pose, towards the side with free
    space and only as far as look_around_min_free_m of it stays in front of the camera.
    Where the view along the path would meet a wall nearer than avoid_wall_view_m (0 = off), the
    heading turns up to 30 degrees towards the freer side (both need path_shaping).
    Keyframes: a new keyframe when the camera moved keyframe_translation_m (tau) or turned
    keyframe_rotation_deg since the last one.
    Path shaping (datagen.path_shaping, before any of this): the planner's shortest path is
    moved sideways to keep path_clearance_m from walls and furniture where the free space allows
    (centred where it is narrower), its corners widened; its end is cut back (at most
    end_max_trim_m) until the last view along the path has end_free_view_m of free space.
    path_shaping false: the planner's path as it is, and look-around sweeps that ignore the
    scene.
    """

    step_m: float = 0.02
    camera_height_m: float = 1.4
    height_jitter_m: float = 0.05
    height_jitter_length_m: float = 3.0
    lookahead_m: float = 1.0
    heading_smoothing_m: float = 0.5
    max_yaw_deg_per_m: float = 90.0
    pitch_deg: float = -5.0
    pitch_jitter_deg: float = 3.0
    stair_pitch_gain: float = 0.5
    look_around_every_m: float = 0.0
    look_around_yaw_deg: float = 60.0
    look_around_step_deg: float = 2.0
    look_around_min_free_m: float = 1.0
    avoid_wall_view_m: float = 0.8
    keyframe_translation_m: float = 0.1
    keyframe_rotation_deg: float = 10.0
    path_shaping: bool = True
    path_clearance_m: float = 0.5
    end_free_view_m: float = 1.0
    end_max_trim_m: float = 2.0


@dataclass
class PerturbConfig:
    """Keyframe perturbations (the paper's rotational and translational noise, "to better
    simulate real-world camera motion"; datagen.perturb).

    Angles are camera-frame yaw (about the camera's vertical axis), pitch (about its x axis),
    roll (about its optical axis); translation is world-frame (x, y = up, z). rotation_deg and
    translation_m are each channel's std.
    mode "smooth" (default): a smooth random process along the dense trajectory, applied to every
      dense pose before keyframes are chosen: per channel sqrt(1 - j^2) * slow + j * fast noise
      (j = jitter_fraction), slow with a 1/e autocorrelation length of correlation_length_m of
      path (a dense step of the trajectory counts as step_m of path, in look-around sweeps too),
      fast (head/hand jitter) of jitter_length_m. Consecutive keyframes then differ by about
      1 degree and tau metres instead of independent draws. A rejected keyframe is re-tried with
      its perturbation halved, then at the planned pose.
    mode "independent": one draw per keyframe from `distribution` ("gaussian": std = the
      magnitude; "uniform": in [-magnitude, magnitude]), redrawn up to max_tries (the old
      behaviour).
    A pose is rejected if the camera centre is within min_clearance_m of geometry (or inside it),
    if fewer than min_valid_depth_fraction of its pixels have a depth in [min_depth_m,
    max_depth_m] (pixels that hit nothing, e.g. holes and windows of a scan, are invalid), if
    the median valid depth is under min_median_depth_m (0 = off), if more than max_near_share
    of its pixels are nearer than near_depth_m (1 = off), or if its grey-level std is under
    min_grey_std (a blank wall; 0 = off). If every candidate fails the unperturbed pose is used
    when it passes; otherwise the keyframe is dropped. Rejections and drops are counted by
    reason in the sequence's manifest entry.
    """

    enabled: bool = True
    mode: str = "smooth"
    distribution: str = "gaussian"
    rotation_deg: List[float] = field(default_factory=lambda: [2.5, 2.0, 1.0])
    translation_m: List[float] = field(default_factory=lambda: [0.03, 0.02, 0.03])
    correlation_length_m: float = 0.75
    jitter_fraction: float = 0.15
    jitter_length_m: float = 0.1
    min_clearance_m: float = 0.1
    min_valid_depth_fraction: float = 0.9
    min_depth_m: float = 0.05
    max_depth_m: float = 30.0
    min_median_depth_m: float = 0.5
    near_depth_m: float = 0.5
    max_near_share: float = 0.5
    min_grey_std: float = 10.0
    max_tries: int = 20


@dataclass
class RenderConfig:
    """Camera model and encoding. fx = fy from the horizontal field of view; principal point at
    the image centre ((W - 1) / 2, (H - 1) / 2: pixel centres at integer coordinates)."""

    width: int = 160
    height: int = 120
    hfov_deg: float = 90.0
    rgb_format: str = "jpg"
    depth_format: str = "png"
    jpeg_quality: int = 95


@dataclass
class DatagenConfig:
    """A whole run. `out` is the dataset folder; the seed and the scene list fix everything
    generated (poses and images do not depend on worker count or order)."""

    out: str = MISSING
    seed: int = 0
    split: str = "train"
    trajectories_per_scene: int = 1
    num_trajectories: int = 0  # > 0: this many in total, spread evenly over the scenes
    scenes: ScenesConfig = field(default_factory=ScenesConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    start_goal: StartGoalConfig = field(default_factory=StartGoalConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    perturb: PerturbConfig = field(default_factory=PerturbConfig)
    render: RenderConfig = field(default_factory=RenderConfig)


def check_config(cfg: DatagenConfig) -> None:
    """Value checks the type system cannot express; raises ValueError naming the key."""
    from slamformer.core.config import ConfigError

    def bad(key: str, why: str):
        raise ConfigError(f"config key '{key}': {why}")

    if cfg.scenes.source not in ("procedural", "hm3d"):
        bad("scenes.source", f"must be 'procedural' or 'hm3d', got '{cfg.scenes.source}'")
    if cfg.scenes.source == "hm3d" and not cfg.scenes.root:
        bad("scenes.root", "required for scenes.source=hm3d")
    if cfg.scenes.source == "procedural" and (cfg.scenes.count < 1 or not cfg.scenes.presets):
        bad("scenes.count", "procedural scenes need count >= 1 and at least one preset")
    if cfg.trajectories_per_scene < 1 and cfg.num_trajectories < 1:
        bad("trajectories_per_scene", "must be >= 1 (or set num_trajectories)")
    if cfg.start_goal.max_geodesic_m and cfg.start_goal.max_geodesic_m < cfg.start_goal.min_geodesic_m:
        bad("start_goal.max_geodesic_m", "is below start_goal.min_geodesic_m")
    if not 0.0 <= cfg.start_goal.floor_change_fraction <= 1.0:
        bad("start_goal.floor_change_fraction", "must be in [0, 1]")
    t = cfg.trajectory
    for key in ("step_m", "keyframe_translation_m", "keyframe_rotation_deg", "lookahead_m", "max_yaw_deg_per_m"):
        if getattr(t, key) <= 0:
            bad(f"trajectory.{key}", "must be > 0")
    if t.step_m > t.keyframe_translation_m:
        bad("trajectory.step_m", "must not exceed trajectory.keyframe_translation_m")
    p = cfg.perturb
    if p.mode not in ("smooth", "independent"):
        bad("perturb.mode", f"must be 'smooth' or 'independent', got '{p.mode}'")
    if p.correlation_length_m <= 0 or p.jitter_length_m <= 0:
        bad("perturb.correlation_length_m", "correlation_length_m and jitter_length_m must be > 0")
    if not 0.0 <= p.jitter_fraction <= 1.0:
        bad("perturb.jitter_fraction", "must be in [0, 1]")
    if not 0.0 <= p.max_near_share <= 1.0:
        bad("perturb.max_near_share", "must be in [0, 1]")
    if p.distribution not in ("gaussian", "uniform"):
        bad("perturb.distribution", f"must be 'gaussian' or 'uniform', got '{p.distribution}'")
    if len(p.rotation_deg) != 3 or len(p.translation_m) != 3:
        bad("perturb.rotation_deg", "rotation_deg (yaw, pitch, roll) and translation_m (x, y, z) need 3 values each")
    if not 0.0 <= p.min_valid_depth_fraction <= 1.0:
        bad("perturb.min_valid_depth_fraction", "must be in [0, 1]")
    r = cfg.render
    if r.width < 8 or r.height < 8 or not 10.0 < r.hfov_deg < 170.0:
        bad("render", "width/height must be >= 8 and hfov_deg in (10, 170)")
    if r.rgb_format not in ("jpg", "png") or r.depth_format not in ("png", "npy"):
        bad("render.rgb_format", "rgb_format must be jpg|png and depth_format png|npy")
