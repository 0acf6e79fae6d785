"""Per-GPU memory of a training config, before you rent the GPUs.

    python -m training.memory --config configs/train/paper.yaml [key=value ...] [--json] [--gpu-gb 80]
        [--processes 32] [--strategy ddp|fsdp] [--accelerate-config configs/accelerate/8gpu_bf16.yaml]

For the config's model (size, frozen parts), mixed precision, gradient checkpointing and
strategy, at its largest resolution bucket and `num_views`, per GPU:

- `weights_mb`   every parameter in float32 (the master copy; exact);
- `grads_mb`     float32 gradients of the trainable ones (exact), plus DDP's bucket copy when
                 several processes train with DDP (accelerate's default, gradient_as_bucket_view off);
- `optimizer_mb` AdamW's exp_avg and exp_avg_sq (float32) and one step scalar per trainable tensor (exact);
                 under FSDP (full shard) these three are divided by the process count, and one
                 decoder block is held whole while it computes (plus one prefetched);
- `activations_mb` the tensors one three-mode step keeps for backward, counted, not modelled:
                 the step runs on the meta device (no memory, no arithmetic) under
                 `torch.autograd.graph.saved_tensors_hooks`, each storage counted once, parameters
                 not counted; attention is counted as the fused kernels the trainer runs on a GPU
                 and a CPU keep it (q, k, v, the output and the log-sum-exp, never the L x L
                 matrix); under gradient checkpointing the inputs of each checkpointed block are
                 counted instead of what it saves; under bf16 / fp16 the float32 count is kept
                 (autocast does not run on the meta device; on a real CPU step of the tiny model
                 bf16 keeps 93-97 % of the float32 bytes: the heads, norms and loss stay float32),
                 so it is an upper bound there, plus autocast's cached 16-bit copy of the
                 trainable weights;
- `peak_mb`      their sum plus the largest single activation again (a backward transient) and
                 a fixed 1 GiB for the CUDA context and allocator slack.

With `--gpu-gb G` it also prints, for every resolution bucket, the most views whose peak fits
in G GB. `--json`: the figures as one JSON object on the last line. The activation count is
checked against a real CPU step of the tiny model in `tests/test_memory.py` (within 25 %, with
and without checkpointing); peaks on real GPUs are in `benchmarks/results/` where measured.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import weakref
from dataclasses import asdict, dataclass
from pathlib import Path
from unittest import mock

from slamformer.core.config import ConfigError, load_config
from slamformer.core.logs import add_logging_args, setup_logging

from training.config import TrainConfig

log = logging.getLogger("training.memory")

MB = 2**20
CONTEXT_MB = 1024.0  # CUDA context + allocator slack: measured values on GPUs sit 0.5-1.5 GB above the tensors


@dataclass
class MemoryEstimate:
    size: str
    strategy: str
    processes: int
    mixed_precision: str
    grad_checkpointing: bool
    resolution: tuple[int, int]   # (W, H)
    views: int
    batch_size: int
    parameters: int
    trainable: int
    weights_mb: float
    grads_mb: float
    optimizer_mb: float
    activations_mb: float
    peak_mb: float


# ---------------------------------------------------------------- counting saved tensors
class _FusedAttention:
    """`F.scaled_dot_product_attention` as the fused kernels keep it for backward: q, k, v, the
    output and a float32 log-sum-exp per query. On the meta device torch would pick the math
    kernel, which keeps the (L, L) probabilities (gigabytes at 12 x 518 px)."""

    def __init__(self):
        import torch

        class Fn(torch.autograd.Function):
            @staticmethod
            def forward(ctx, q, k, v):
                out = q.new_empty(*q.shape[:-1], v.shape[-1])
                lse = q.new_empty(q.shape[:-1], dtype=torch.float32)
                ctx.save_for_backward(q, k, v, out, lse)
                return out

            @staticmethod
            def backward(ctx, grad):  # never run: the planner does not back-propagate
                q, k, v, _, _ = ctx.saved_tensors
                return torch.zeros_like(q), torch.zeros_like(k), torch.zeros_like(v)

        self.fn = Fn

    def __call__(self, q, k, v, attn_mask=None, dropout_p=0.0, is_causal=False, scale=None, **_):
        return self.fn.apply(q, k, v)


class SavedTensorCounter:
    """Unique storages an autograd graph keeps (saved tensors, and the inputs of checkpointed
    regions, which the recomputation holds), parameters excluded."""

    def __init__(self, parameters):
        self.exclude = {p.untyped_storage()._cdata for p in parameters}
        self._seen: dict[int, tuple[int, "weakref.ref"]] = {}
        self.storages: dict[int, int] = {}  # what `freeze` found alive

    def add(self, t) -> None:
        import torch

        if isinstance(t, torch.Tensor):
            s = t.untyped_storage()
            if s._cdata not in self.exclude:
                self._seen[s._cdata] = (s.nbytes(), weakref.ref(t))

    def freeze(self) -> None:
        """Keep what is still alive while the graph is: a tensor saved by a part of the graph that
        was dropped (an intermediate nothing uses) is freed, as on a GPU, and not counted."""
        self.storages = {k: n for k, (n, ref) in self._seen.items() if ref() is not None}

    @property
    def total_bytes(self) -> int:
        return sum(self.storages.values())

    @property
    def largest_bytes(self) -> int:
        return max(self.storages.values(), default=0)

    @contextlib.contextmanager
    def recording(self, fused_attention: bool):
        import torch
        import torch.nn.functional as F
        import torch.utils.checkpoint as tc

        original_checkpoint = tc.checkpoint

        def checkpoint(fn, *args, **kwargs):
            for a in args:
                self.add(a)
            return original_checkpoint(fn, *args, **kwargs)

        def pack(t):
            self.add(t)
            return t

        patches = [mock.patch.object(tc, "checkpoint", checkpoint)]
        if fused_attention:
            attn = _FusedAttention()
            patches += [mock.patch.object(F, "scaled_dot_product_attention", attn),
                        mock.patch("slamformer.layers.attention.scaled_dot_product_attention", attn)]
        with contextlib.ExitStack() as stack:
            for p in patches:
                stack.enter_context(p)
            stack.enter_context(torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t))
            yield self


def step_batch(batch_size: int, views: int, width: int, height: int, device, dtype):
    """A synthetic batch with the trainer's keys and shapes (values do not matter for counting)."""
    import torch

    B, N, H, W = batch_size, views, height, width
    eye = torch.eye(4, device=device).expand(B, N, 4, 4).clone()
    K = torch.tensor([[W / 2.0, 0, W / 2.0], [0, W / 2.0, H / 2.0], [0, 0, 1]], device=device).expand(B, N, 3, 3).clone()
    return {"images": torch.rand(B, N, 3, H, W, device=device, dtype=dtype),
            "depth": torch.ones(B, N, H, W, device=device), "valid": torch.ones(B, N, H, W, device=device, dtype=torch.bool),
            "K": K, "cam2world": eye, "local_points": torch.ones(B, N, H, W, 3, device=device),
            "world_points": torch.ones(B, N, H, W, 3, device=device), "metric": torch.ones(B, device=device, dtype=torch.bool)}


def count_step_activations(model, batch: dict, loss_cfg, fused_attention: bool = True) -> SavedTensorCounter:
    """Run one three-mode step forward and its loss (as `training.train` does) under the
    counter; `model` may live on the meta device."""
    import torch

    from training.losses import three_mode_loss
    from training.step import ThreeModeStep

    counter = SavedTensorCounter(model.parameters())
    with counter.recording(fused_attention):
        counter.add(batch["images"])
        outputs = ThreeModeStep(model)(batch["images"])
        outputs = {m: {k: v.float() for k, v in o.items() if k != "map_tokens"} for m, o in outputs.items()}
        with torch.autocast(device_type="cpu", enabled=False):
            total, _ = three_mode_loss(outputs, batch, loss_cfg)
        counter.freeze()  # while `total` holds the graph
    del total
    return counter


# ---------------------------------------------------------------- the estimate
def meta_model(cfg: TrainConfig):
    """The run's network on the meta device, frozen and checkpointed as `training.train` builds it."""
    import torch

    from slamformer.model import SLAMFormer
    from training.lora import set_trainable_parts

    m = cfg.model
    size = "large" if m.size == "auto" else m.size
    with torch.device("meta"):
        model = SLAMFormer(size, conv_point_head=m.conv_point_head, attn_impl="blocks")
    set_trainable_parts(model, m)  # frozen parts, or LoRA's adapters only
    if m.grad_checkpointing:
        model.set_grad_checkpointing(decoder=True, heads=True)
    return model.train()


def estimate(cfg: TrainConfig, views: int | None = None, resolution: tuple[int, int] | None = None,
             processes: int = 1, strategy: str = "ddp") -> MemoryEstimate:
    """Per-GPU memory of one training step of `cfg` (see the module docstring)."""
    import torch

    if strategy not in ("ddp", "fsdp"):
        raise ConfigError(f"strategy must be ddp or fsdp, got {strategy!r}")
    if processes < 1:
        raise ConfigError(f"processes must be >= 1, got {processes}")
    views = views or max(s.num_views for s in cfg.data.sources)
    if resolution is None:
        resolution = tuple(max(cfg.data.buckets.resolutions, key=lambda r: r[0] * r[1]))
    width, height = int(resolution[0]), int(resolution[1])
    half = cfg.mixed_precision in ("bf16", "fp16")

    model = meta_model(cfg)
    params = list(model.parameters())
    n_all = sum(p.numel() for p in params)
    trainable = [p for p in params if p.requires_grad]
    n_train = sum(p.numel() for p in trainable)
    weights = 4.0 * n_all
    grads = 4.0 * n_train
    optimizer = 8.0 * n_train + 4.0 * len(trainable)
    shard = processes if strategy == "fsdp" else 1
    if strategy == "ddp" and processes > 1:
        grads *= 2  # DDP's gradient buckets: a second copy of the gradients
    weights, grads, optimizer = weights / shard, grads / shard, optimizer / shard
    if strategy == "fsdp" and processes > 1:  # one decoder block gathered whole, one prefetched
        block = max(sum(p.numel() for p in b.parameters()) for b in model.decoder)
        weights += 2 * 4.0 * block

    batch = step_batch(cfg.batch_size, views, width, height, "meta", torch.float32)
    counter = count_step_activations(model, batch, cfg.loss)
    activations = float(counter.total_bytes)
    if half:  # autocast keeps a 16-bit copy of every trainable weight it casts, for the step
        activations += 2.0 * n_train
    peak = weights + grads + optimizer + activations + counter.largest_bytes + CONTEXT_MB * MB
    return MemoryEstimate(
        size="large" if cfg.model.size == "auto" else cfg.model.size, strategy=strategy, processes=processes, mixed_precision=cfg.mixed_precision or "no",
        grad_checkpointing=cfg.model.grad_checkpointing, resolution=(width, height), views=views,
        batch_size=cfg.batch_size, parameters=n_all, trainable=n_train,
        weights_mb=weights / MB, grads_mb=grads / MB, optimizer_mb=optimizer / MB, activations_mb=activations / MB,
        peak_mb=peak / MB)


def most_views(cfg: TrainConfig, resolution, gpu_gb: float, processes: int, strategy: str, limit: int = 128) -> int:
    """The most views (>= 2) whose peak fits in `gpu_gb`, 0 if not even 2.

    Each estimate is a meta-device step (minutes for `large`), so few are made. The peak grows
    with the views nearly in proportion (the activations of both attention kinds are linear in
    the views with fused kernels): the first view count tried is where the line through the
    peaks at 2 and `limit` crosses the budget, then its neighbour on the other side; on such a
    line that settles it (4 estimates instead of bisection's 9 up to 128). What is left of the
    bracket is bisected, so any growing curve gets the same answer (at most 11 estimates)."""
    budget = gpu_gb * 1024.0
    peaks: dict[int, float] = {}

    def fits(n: int) -> bool:
        if n not in peaks:
            peaks[n] = estimate(cfg, n, resolution, processes, strategy).peak_mb
        return peaks[n] <= budget

    lo, hi = 2, limit  # fits(lo), not fits(hi)
    if not fits(lo):
        return 0
    if fits(hi):
        return hi
    crossing = lo + (budget - peaks[lo]) * (hi - lo) / (peaks[hi] - peaks[lo])
    guess = min(max(int(crossing), lo + 1), hi - 1)
    if fits(guess):
        lo = guess
        if guess + 1 < hi:
            lo, hi = (guess + 1, hi) if fits(guess + 1) else (lo, guess + 1)
    else:
        hi = guess
        if guess - 1 > lo:
            lo, hi = (guess - 1, hi) if fits(guess - 1) else (lo, guess - 1)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return lo


def processes_from_accelerate(path: str | None) -> tuple[int, str] | None:
    """(num_processes, strategy) of an accelerate config file, or None."""
    if not path:
        return None
    import yaml

    try:
        acc = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: not a readable accelerate config ({exc})") from None
    if not isinstance(acc, dict):
        raise ConfigError(f"{path}: not an accelerate config (a YAML mapping with num_processes, distributed_type)")
    strategy = "fsdp" if str(acc.get("distributed_type", "")).upper() == "FSDP" else "ddp"
    processes = acc.get("num_processes", 1)
    if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
        raise ConfigError(f"{path}: num_processes must be a whole number >= 1, got {processes!r}")
    # accelerate's num_processes is the total over all machines (num_machines x per machine)
    return processes, strategy


def format_table(e: MemoryEstimate) -> str:
    w, h = e.resolution
    lines = [f"{e.size} SLAM-Former, {e.parameters / 1e6:.0f} M parameters ({e.trainable / 1e6:.0f} M trainable); "
             f"{e.strategy} over {e.processes} process(es), mixed precision {e.mixed_precision}, "
             f"checkpointing {'on' if e.grad_checkpointing else 'off'}; batch {e.batch_size} x {e.views} views at {w}x{h}",
             f"  weights_mb      {e.weights_mb:10.0f}", f"  grads_mb        {e.grads_mb:10.0f}",
             f"  optimizer_mb    {e.optimizer_mb:10.0f}", f"  activations_mb  {e.activations_mb:10.0f}",
             f"  peak_mb         {e.peak_mb:10.0f}  ({e.peak_mb / 1024:.1f} GB per GPU)"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.memory", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True, help="a training config (configs/train/*.yaml)")
    parser.add_argument("overrides", nargs="*", help="key=value overrides of TrainConfig")
    parser.add_argument("--gpu-gb", type=float, default=None, help="also print the most views that fit at each bucket")
    parser.add_argument("--processes", type=int, default=None, help="GPUs in the run (default: the accelerate config's, else 1)")
    parser.add_argument("--strategy", choices=("ddp", "fsdp"), default=None, help="default: the accelerate config's, else ddp")
    parser.add_argument("--accelerate-config", default=None, help="an accelerate config: its num_processes and strategy")
    parser.add_argument("--json", action="store_true", help="the figures as JSON on the last line")
    add_logging_args(parser)
    args = parser.parse_intermixed_args(argv)
    setup_logging(args.quiet, args.verbose)
    try:
        cfg = load_config(TrainConfig, args.config, args.overrides)
        from_acc = processes_from_accelerate(args.accelerate_config) or (1, "ddp")
        processes = args.processes or from_acc[0]
        strategy = args.strategy or from_acc[1]
        e = estimate(cfg, processes=processes, strategy=strategy)
        print(format_table(e))
        result = asdict(e)
        if args.gpu_gb:
            fit = {}
            print(f"most views per GPU of {args.gpu_gb:g} GB:")
            for res in cfg.data.buckets.resolutions:
                n = most_views(cfg, tuple(res), args.gpu_gb, processes, strategy)
                fit[f"{res[0]}x{res[1]}"] = n
                print(f"  {res[0]}x{res[1]}: {n if n else 'none (not even 2 views)'}")
            result["gpu_gb"] = args.gpu_gb
            result["most_views"] = fit
        if args.json:
            print(json.dumps(result))
    except ConfigError as exc:
        print(f"memory: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("memory: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
