"""The SLAM runner's configuration (one typed dataclass, read with `slamformer.core.config`).

`configs/slam/default.yaml` holds the published settings: 518 px wide input, keyframes by
translation tau = 0.1 (no rotation threshold), backend every T = 10 keyframes, no KV pruning
(the paper's numbers use 100 % of the KV; the published demo's 0.5 default is defect 5 in
OFFICIAL_SLAM.md). Imports no torch.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from slamformer.core.config import ConfigError

SCHEDULES = ("none", "constant", "sqrt", "log")
KEYFRAME_MODES = ("detect", "all")
VIEWERS = ("none", "rerun")
VIEWER_LIVE = ("auto", "spawn", "connect", "serve", "off")  # slamformer.core.viewer.LIVE_MODES
DTYPES = ("float32", "bfloat16", "float16")


@dataclass
class KeyframeConfig:
    # "detect": the published 2-frame test on (last keyframe, frame); "all": every frame is a
    # keyframe (for inputs that are keyframes already, and for the equivalence tests).
    mode: str = "detect"
    tau: float = 0.1            # camera-centre distance threshold, in the network's output scale
    rotation_deg: float = 0.0   # relative rotation threshold in degrees; 0 = off (as published)


@dataclass
class BackendConfig:
    enabled: bool = True        # false = frontend only (the paper's Table 6 ablation)
    every: int = 10             # T: a backend pass after every T-th keyframe, and one at the end


@dataclass
class PruningConfig:
    schedule: str = "none"      # none | constant | sqrt | log (formulas in slamformer.slam.pruning)
    gamma: float = 0.5          # retention ratio of the constant schedule
    pool_frames: int = 10       # n0 of the sqrt / log schedules: no pruning up to n0 keyframes


@dataclass
class OutputConfig:
    per_frame_poses: bool = False   # trajectory.txt holds every input frame, not only keyframes
    conf_percentile: float = 15.0   # points.ply drops points below this global confidence percentile
    voxel_size_m: float = 0.0       # points.ply voxel downsampling (output units); 0 = off
    dense_npz: bool = False         # keyframes.npz also holds per-keyframe points, conf and colours
    frontend_outputs: bool = False  # keep each keyframe's frontend outputs (heads run at every step)


@dataclass
class ViewerConfig:
    """`viewer=rerun` (the short form of viewer.kind=rerun) logs the run as it goes: each keyframe's
    image, depth, pose and frustum, the trajectory so far and the growing point cloud, then the
    final (backend-refined) poses and map; see slamformer.slam.viewer. Needs the `viz` extra."""
    SHORTHAND = "kind"          # `viewer=rerun` on the command line sets viewer.kind
    kind: str = "none"          # none | rerun
    save: str = ""              # write the recording to this .rrd as the run goes (open later: rerun PATH)
    live: str = "auto"          # auto | spawn | connect | serve | off; auto: none with save=, else spawn (needs a display)
    url: str = ""               # live=connect: the viewer's gRPC URL (default rerun+http://127.0.0.1:9876/proxy)
    grpc_port: int = 9876       # live=spawn / serve: the viewer's gRPC port
    web_port: int = 9090        # live=serve: the web viewer's HTTP port
    points_per_keyframe: int = 20000   # live cloud: at most this many of each keyframe's confident points
    max_map_points: int = 2_000_000    # final map (points.ply's points): a random subset beyond this


@dataclass
class SLAMConfig:
    image_width: int = 518          # width after resize (518 or 224 for the published weights)
    stride: int = 1                 # keep every stride-th input frame
    max_frames: int = 0             # 0 = all
    device: str = "auto"            # auto | cpu | cuda | cuda:N
    dtype: str = "float32"          # autocast dtype on CUDA (bfloat16 for speed); CPU runs float32
    model_size: str = ""            # only for checkpoints that do not say their size (e.g. plain state dicts)
    head_chunk: int = 16            # keyframes per head pass for the final outputs (bounds memory)
    keyframe: KeyframeConfig = field(default_factory=KeyframeConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    pruning: PruningConfig = field(default_factory=PruningConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    viewer: ViewerConfig = field(default_factory=ViewerConfig)


def validate(cfg: SLAMConfig) -> SLAMConfig:
    """Range and choice checks the type system cannot express; raises ConfigError."""
    def bad(key, msg):
        raise ConfigError(f"key '{key}': {msg}")
    if cfg.image_width <= 0:
        bad("image_width", f"must be positive, got {cfg.image_width}")
    if cfg.stride < 1:
        bad("stride", f"must be >= 1, got {cfg.stride}")
    if cfg.max_frames < 0:
        bad("max_frames", f"must be >= 0, got {cfg.max_frames}")
    if cfg.dtype not in DTYPES:
        bad("dtype", f"must be one of {DTYPES}, got {cfg.dtype!r}")
    if cfg.head_chunk < 1:
        bad("head_chunk", f"must be >= 1, got {cfg.head_chunk}")
    if cfg.keyframe.mode not in KEYFRAME_MODES:
        bad("keyframe.mode", f"must be one of {KEYFRAME_MODES}, got {cfg.keyframe.mode!r}")
    if cfg.keyframe.rotation_deg < 0:
        bad("keyframe.rotation_deg", f"must be >= 0 (0 = off), got {cfg.keyframe.rotation_deg}")
    if cfg.backend.every < 2:
        # T = 1 would ask for a backend after the first keyframe, before anything is mapped.
        bad("backend.every", f"must be >= 2, got {cfg.backend.every}")
    if cfg.pruning.schedule not in SCHEDULES:
        bad("pruning.schedule", f"must be one of {SCHEDULES}, got {cfg.pruning.schedule!r}")
    if not 0.0 < cfg.pruning.gamma <= 1.0:
        bad("pruning.gamma", f"must be in (0, 1], got {cfg.pruning.gamma}")
    if cfg.pruning.pool_frames < 1:
        bad("pruning.pool_frames", f"must be >= 1, got {cfg.pruning.pool_frames}")
    if not 0.0 <= cfg.output.conf_percentile < 100.0:
        bad("output.conf_percentile", f"must be in [0, 100), got {cfg.output.conf_percentile}")
    if cfg.output.voxel_size_m < 0:
        bad("output.voxel_size_m", f"must be >= 0, got {cfg.output.voxel_size_m}")
    v = cfg.viewer
    if v.kind not in VIEWERS:
        bad("viewer.kind", f"must be one of {VIEWERS}, got {v.kind!r}")
    if v.live not in VIEWER_LIVE:
        bad("viewer.live", f"must be one of {VIEWER_LIVE}, got {v.live!r}")
    if v.kind == "none" and (v.save or v.live not in ("auto", "off")):
        bad("viewer.kind", "is none, but viewer.save / viewer.live are set: add viewer=rerun")
    for key in ("points_per_keyframe", "max_map_points"):
        if getattr(v, key) < 1:
            bad(f"viewer.{key}", f"must be >= 1, got {getattr(v, key)}")
    for key in ("grpc_port", "web_port"):
        if not 0 < getattr(v, key) < 65536:
            bad(f"viewer.{key}", f"must be a port number, got {getattr(v, key)}")
    return cfg
