"""The trainer's typed configuration (one YAML under configs/train/ plus key=value overrides).

    cfg = load_config(TrainConfig, "configs/train/tiny.yaml", ["out=/runs/a", "optim.lr=3e-5"])

Defaults are the published recipe (OFFICIAL_TRAINING.md section 3) where one exists; the
embedded default run (`configs/train/tiny.yaml`) overrides the sizes. Plain dataclasses,
validated by `check_train_config`; no torch import here.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

from slamformer.core.config import ConfigError

from training.data.config import DataConfig, SourceConfig
from training.losses import LossConfig

MIXED_PRECISION = ("", "no", "bf16", "fp16")


@dataclass
class LoRAConfig:
    """Low-rank adapters (`training.lora`): only they train; the final weights are merged."""
    rank: int = 0         # 0 = off (full fine-tuning of whatever `model.freeze_*` leaves trainable)
    alpha: float = 16.0   # the adapters' scale is alpha / rank
    targets: List[str] = field(default_factory=lambda: ["decoder.*.attn.*", "decoder.*.mlp.*", "*_decoder.blocks.*"])
    # fnmatch patterns over nn.Linear module names (decoder.3.attn.qkv, camera_decoder.blocks.0.mlp.fc1)


@dataclass
class ModelConfig:
    size: str = "large"            # tiny / small / large (the published network); auto = from `init`
    conv_point_head: bool = False  # the V1.1 point head (a random-init run; `init` decides otherwise)
    freeze_encoder: bool = True    # the published code freezes the DINOv2 encoder ...
    freeze_register_token: bool = True  # ... and the decoder's register token
    freeze_camera_head: bool = False    # the paper's variant (the published code trains it)
    grad_checkpointing: bool = False    # recompute decoder and head activations in backward
    attn_impl: str = "auto"        # auto / blocks / flex / dense (the reference the published code runs)
    init_std: float = 0.02         # random init's Linear std (published 0.02); 0 = 0.02 * sqrt(1024 / width)
    lora: LoRAConfig = field(default_factory=LoRAConfig)  # rank > 0: adapters only (freeze_* then moot)


@dataclass
class OptimConfig:
    lr: float = 1e-5               # peak
    min_lr: float = 1e-8
    warmup_epochs: float = 0.5     # linear warmup, then half a cosine down to min_lr at the end of the run
    betas: List[float] = field(default_factory=lambda: [0.9, 0.95])
    weight_decay: float = 0.05     # on weights with ndim > 1 not named *.bias; 0 on biases and 1-D params
    clip_grad: float = 1.0         # global L2 norm (0 = off)
    grad_accum: int = 1            # micro-batches per optimizer step (accelerator.accumulate)


@dataclass
class ValConfig:
    """Held-out sequences scored every `eval_every` steps and at the end."""

    sources: List[SourceConfig] = field(default_factory=list)
    resolution: List[int] = field(default_factory=list)  # [W, H]; empty = the first training bucket
    batch_size: int = 1
    seed: int = 1234               # the validation draws (views), fixed for the whole run
    at_start: bool = False         # also validate the initial weights (before/after for fine-tuning)
    slam_sequences: int = 0        # also run the SLAM evaluation (ATE, Chamfer) on this many sequences


@dataclass
class CheckpointConfig:
    keep_last: int = 2             # complete checkpoints kept (older ones are deleted)


@dataclass
class LoggingConfig:
    log_every: int = 10            # steps between metrics.jsonl lines (and tracker logs)
    tensorboard: bool = True       # accelerate's TensorBoard tracker under out/tensorboard


@dataclass
class FaultConfig:
    """Deliberate faults, for testing the recovery paths (never set in a real run)."""

    nan_loss_steps: List[int] = field(default_factory=list)  # steps whose loss is made NaN on rank 0
    save_first_step_grads: bool = False  # write out/first_step_grads.safetensors (averaged, before clipping)


@dataclass
class TrainConfig:
    out: str = "outputs/train"     # the run folder
    data_root: str = "/data"       # for ${data_root} in the configs' dataset paths
    seed: int = 0
    epochs: int = 10               # used when max_steps = 0
    max_steps: int = 0             # optimizer steps; 0 = `epochs` epochs
    batch_size: int = 1            # sequences per process and micro-batch
    num_workers: int = 2           # DataLoader workers per process
    save_every: int = 1000         # steps between checkpoints (and one at the end)
    eval_every: int = 0            # steps between validations (0 = only at the end); needs val.sources
    init: str = ""                 # checkpoint loaded with slamformer.load_pretrained ("" = random init)
    init_required: bool = False    # configs that fine-tune a published model refuse to start from random
    mixed_precision: str = ""      # "" = accelerate's setting (launch flag / config), else no / bf16 / fp16
    max_consecutive_skips: int = 5  # non-finite steps in a row before the run stops
    find_unused_parameters: bool = False  # DDP; needed only if some trainable parameter gets no gradient
    data: DataConfig = field(default_factory=DataConfig)
    val: ValConfig = field(default_factory=ValConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    fault: FaultConfig = field(default_factory=FaultConfig)


def check_train_config(cfg: TrainConfig) -> None:
    """Reject values the trainer cannot honour, naming the key (ConfigError)."""
    from slamformer.model import SIZES

    def bad(key, msg):
        raise ConfigError(f"key '{key}': {msg}")

    if not cfg.out:
        bad("out", "the run folder must be set")
    if cfg.init_required and not cfg.init:
        bad("init", "this config starts from a published or own checkpoint: set init=PATH "
                    "(SLAM-Former .pth, Pi3 model.safetensors, or a run's model.safetensors)")
    if cfg.model.size not in (*SIZES, "auto"):
        bad("model.size", f"{cfg.model.size!r} is not one of {list(SIZES) + ['auto']}")
    if cfg.model.size == "auto" and not cfg.init:
        bad("model.size", "'auto' takes the size from `init`, which is not set")
    if cfg.mixed_precision in ("False", "false"):  # YAML reads a bare `no` (mixed_precision=no) as false
        cfg.mixed_precision = "no"
    if cfg.mixed_precision not in MIXED_PRECISION:
        bad("mixed_precision", f"{cfg.mixed_precision!r} is not one of {list(MIXED_PRECISION)}")
    if cfg.max_steps < 0 or cfg.epochs < 1 and cfg.max_steps == 0:
        bad("max_steps", "must be >= 0, and epochs >= 1 when it is 0")
    for key in ("batch_size", "save_every", "max_consecutive_skips"):
        if getattr(cfg, key) < 1:
            bad(key, f"must be >= 1, got {getattr(cfg, key)}")
    if cfg.num_workers < 0 or cfg.eval_every < 0:
        bad("num_workers / eval_every", "must be >= 0")
    if cfg.optim.grad_accum < 1:
        bad("optim.grad_accum", "must be >= 1")
    if cfg.optim.lr <= 0 or cfg.optim.min_lr < 0 or cfg.optim.min_lr > cfg.optim.lr:
        bad("optim.lr", f"need 0 <= min_lr <= lr and lr > 0, got lr={cfg.optim.lr}, min_lr={cfg.optim.min_lr}")
    if len(cfg.optim.betas) != 2 or not all(0 <= b < 1 for b in cfg.optim.betas):
        bad("optim.betas", f"two values in [0, 1), got {list(cfg.optim.betas)}")
    if cfg.optim.warmup_epochs < 0 or cfg.optim.clip_grad < 0 or cfg.optim.weight_decay < 0:
        bad("optim", "warmup_epochs, clip_grad and weight_decay must be >= 0")
    if cfg.val.resolution and (len(cfg.val.resolution) != 2 or min(cfg.val.resolution) < 14):
        bad("val.resolution", f"[W, H] with multiples of 14, got {list(cfg.val.resolution)}")
    lora = cfg.model.lora
    if lora.rank < 0 or lora.alpha <= 0 or (lora.rank and not lora.targets):
        bad("model.lora", f"rank >= 0 (0 = off), alpha > 0 and at least one target, got rank={lora.rank}, "
                          f"alpha={lora.alpha}, targets={list(lora.targets)}")
    if cfg.eval_every and not cfg.val.sources:
        bad("eval_every", "validation needs val.sources (held-out sequences)")
    if cfg.val.sources and cfg.val.batch_size < 1:
        bad("val.batch_size", "must be >= 1")
    if cfg.logging.log_every < 1 or cfg.checkpoint.keep_last < 1:
        bad("logging.log_every / checkpoint.keep_last", "must be >= 1")
    from training.losses import CONF_ACTIVATIONS

    if cfg.loss.conf_activation not in CONF_ACTIVATIONS:
        bad("loss.conf_activation", f"{cfg.loss.conf_activation!r} is not one of {list(CONF_ACTIVATIONS)}")
    if cfg.loss.normal_weight < 0:
        bad("loss.normal_weight", f"must be >= 0, got {cfg.loss.normal_weight}")
    patch = 14
    for W, H in cfg.data.buckets.resolutions:
        if W % patch or H % patch:
            bad("data.buckets.resolutions", f"[{W}, {H}] is not a multiple of the {patch} px patch")
