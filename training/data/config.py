"""Typed configuration of the training data: sources, resolution buckets, colour jitter.

Plain dataclasses, used as OmegaConf structured schemas by `slamformer.core.config.load_config`
(the trainer's config embeds `DataConfig` as its `data` field). Defaults follow the paper's
recipe (reference/DATASETS.md): 12 views per sample, one resolution per batch from 518 x {392,
336, 294, 266, 210, 154} at weights 2:2:2:1:1:1, a random zoom of up to 16 px, and one colour
jitter (brightness, contrast, saturation 0.5-1.5, hue +-0.1) shared by the views of a sample.
Imports nothing from the model.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

from slamformer.core.config import ConfigError

# The paper's buckets (width x height); heights are multiples of the 14 px patch.
RESOLUTIONS_518: List[List[int]] = [[518, 392], [518, 336], [518, 294], [518, 266], [518, 210], [518, 154]]
WEIGHTS_518: List[float] = [2.0, 2.0, 2.0, 1.0, 1.0, 1.0]
# The 224 family (fast experiments, CPU tests): the same aspect ratios at width 224, rounded to
# the patch size, plus the square DUSt3R-style 224 x 224.
RESOLUTIONS_224: List[List[int]] = [[224, 224], [224, 168], [224, 154], [224, 126], [224, 112], [224, 70]]
WEIGHTS_224: List[float] = [2.0, 2.0, 2.0, 1.0, 1.0, 1.0]


@dataclass
class SourceConfig:
    """One data source (a converted dataset or a generated one).

    Either `paths` (dataset folders holding `manifest.json` + `shards/`: random access, exact
    epochs and resume) or `urls` (any shard URL webdataset opens, e.g. `pipe:aws s3 cp s3://b/x.tar -`
    or brace patterns: streamed, see `training.data.loader.build_stream_loader`).
    Size in the epoch: `samples_per_epoch` > 0 fixes the count; otherwise `weight` is the
    probability weight of this source among the weighted ones (see `DataConfig.samples_per_epoch`).
    """

    name: str = "source"
    paths: List[str] = field(default_factory=list)
    urls: List[str] = field(default_factory=list)
    samples_per_epoch: int = 0
    weight: float = 0.0
    metric: Optional[bool] = None  # None: from the manifest (`source.metric`), else True
    # Which sequences of the folders to use: fnmatch patterns on the sequence id (e.g. hold out
    # whole sequences for validation: `exclude_sequences: ["*_001"]` here, `sequences: ["*_001"]`
    # in the validation source). Empty `sequences` = all.
    sequences: List[str] = field(default_factory=list)
    exclude_sequences: List[str] = field(default_factory=list)
    num_views: int = 12
    max_interval: int = 8  # largest stride between consecutive ordered views, in frames
    unordered_prob: float = 0.0  # chance a sample is an unordered subset instead of a subsequence
    # Streaming only: sequences held in the buffer views are drawn from (each held as raw bytes:
    # a 300-frame 640x480 sequence is ~110 MB, per worker and source), and draws per sequence.
    stream_buffer_sequences: int = 4
    stream_draws_per_sequence: int = 1


@dataclass
class BucketConfig:
    """Resolution buckets: one (W, H) per batch, drawn with `weights`."""

    resolutions: List[List[int]] = field(default_factory=lambda: [list(r) for r in RESOLUTIONS_518])
    weights: List[float] = field(default_factory=lambda: list(WEIGHTS_518))
    zoom_px: int = 16  # random extra scale: the resized image overshoots the target by 0..zoom_px


@dataclass
class JitterConfig:
    """Colour jitter, one draw per sample, shared by all its views (0 disables a term)."""

    prob: float = 1.0
    brightness: float = 0.5  # factor in [1 - b, 1 + b]
    contrast: float = 0.5
    saturation: float = 0.5
    hue: float = 0.1  # shift in [-h, h] of the full hue circle


@dataclass
class DataConfig:
    """Everything the training loader needs besides (rank, world size, epoch, batch, workers, seed)."""

    sources: List[SourceConfig] = field(default_factory=list)
    # Number of draws shared by the sources that give a `weight` (not `samples_per_epoch`);
    # 0 is allowed only when every source fixes its own count.
    samples_per_epoch: int = 0
    buckets: BucketConfig = field(default_factory=BucketConfig)
    jitter: JitterConfig = field(default_factory=JitterConfig)
    pin_memory: bool = False
    prefetch_factor: int = 2
    # A frame whose members exist but do not decode (a corrupt JPEG, a truncated depth PNG):
    # False stops the run at the first one, naming it. True replaces it by the nearest frame of
    # its sequence that decodes, counts it (the batch's `bad_frames`) and logs its sample key,
    # and stops the run once more than `max_bad_frame_fraction` of the frames a loader process
    # read failed (judged over at least training.data.reader.BadFrameBudget.MIN_FRAMES frames).
    skip_bad_frames: bool = False
    max_bad_frame_fraction: float = 0.001


def check_data_config(cfg: DataConfig) -> None:
    """Reject values the loaders cannot honour, naming the source and key (called by the builders).
    `ConfigError` (a ValueError): a user's config mistake, exit 2 in the CLIs."""
    if not cfg.sources:
        raise ConfigError("data.sources is empty")
    names = [s.name for s in cfg.sources]
    if len(set(names)) != len(names):
        raise ConfigError(f"data.sources: names must be unique, got {names}")
    for s in cfg.sources:
        where = f"data.sources '{s.name}'"
        if not s.paths and not s.urls:
            raise ConfigError(f"{where}: set paths (dataset folders) or urls (shard URLs)")
        if s.num_views < 1 or s.max_interval < 1:
            raise ConfigError(f"{where}: num_views ({s.num_views}) and max_interval ({s.max_interval}) must be >= 1")
        if not 0.0 <= s.unordered_prob <= 1.0:
            raise ConfigError(f"{where}: unordered_prob {s.unordered_prob} is not in [0, 1]")
        if s.samples_per_epoch < 0 or s.weight < 0:
            raise ConfigError(f"{where}: samples_per_epoch and weight must be >= 0")
        if s.samples_per_epoch == 0 and s.weight == 0:
            raise ConfigError(f"{where}: give samples_per_epoch (a count) or weight (a share of data.samples_per_epoch)")
        if s.stream_buffer_sequences < 1 or s.stream_draws_per_sequence < 1:
            raise ConfigError(f"{where}: stream_buffer_sequences and stream_draws_per_sequence must be >= 1")
    b = cfg.buckets
    if not b.resolutions or len(b.resolutions) != len(b.weights):
        raise ConfigError(f"data.buckets: {len(b.resolutions)} resolutions but {len(b.weights)} weights")
    for r in b.resolutions:
        if len(r) != 2 or min(r) < 1:
            raise ConfigError(f"data.buckets.resolutions: {list(r)} is not [W, H] with positive sizes")
    if b.zoom_px < 0:
        raise ConfigError(f"data.buckets.zoom_px {b.zoom_px} must be >= 0")
    if not 0.0 <= cfg.max_bad_frame_fraction < 1.0:
        raise ConfigError(f"data.max_bad_frame_fraction {cfg.max_bad_frame_fraction} is not in [0, 1)")
    j = cfg.jitter
    if not 0.0 <= j.prob <= 1.0 or min(j.brightness, j.contrast, j.saturation, j.hue) < 0 or j.hue > 0.5:
        raise ConfigError(f"data.jitter: prob in [0, 1], factors >= 0 and hue in [0, 0.5], got {j}")
