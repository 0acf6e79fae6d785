"""Overfit one batch: the first check when a run sits at its baselines.

    python -m training.overfit --config configs/train/tiny.yaml [key=value ...] [--steps 300]

Takes the first batch of the config's training data (its first resolution bucket, no zoom, no
colour jitter), trains the config's model on it alone with the config's loss and optimiser
settings (AdamW, the published decay groups, warmup then cosine, global-norm clipping), and
prints the full mode's depth AbsRel, rotation error and translation-direction error beside the
trivial baselines of the same views (constant depth, identity poses). A model and loss that
cannot overfit one batch cannot learn from data; one that can rules out the network, the loss
and the optimiser, and leaves the data, the schedule and the budget to look at.
Exit codes: 0 when the batch is overfit (AbsRel <= 0.3 x constant depth, rotation <= 0.3 x
identity, translation direction <= 20 deg), 1 when it is not, 2 for a config problem.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass

import torch

from slamformer.core.config import ConfigError, load_config
from slamformer.core.logs import add_logging_args, progress, setup_logging

log = logging.getLogger("training.overfit")

# What "overfit" means here (issue 21's bar): a fraction of the trivial baselines' errors.
DEPTH_RATIO, ROTATION_RATIO, TRANS_DIR_DEG = 0.3, 0.3, 20.0


@dataclass
class BatchScore:
    abs_rel: float            # full mode, after the per-view median scale fit
    rot_err_deg: float
    trans_dir_err_deg: float


def _mean_score(metrics: dict) -> BatchScore:
    return BatchScore(float(metrics["abs_rel"].nanmean()), float(metrics["rot_err_deg"].mean()),
                      float(metrics["trans_dir_err_deg"].mean()))


def batch_scores(outputs: dict, batch: dict) -> BatchScore:
    """The full mode's validation metrics (`training.validation.view_metrics`) on one batch."""
    from training.validation import view_metrics

    return _mean_score(view_metrics({k: outputs["full"][k].detach() for k in ("local_points", "camera_poses")}, batch))


def baseline_scores(batch: dict) -> BatchScore:
    """The same metrics for a constant depth map and identity poses (a camera that never moves)."""
    from training.validation import baseline_metrics

    return _mean_score(baseline_metrics(batch))


def is_overfit(score: BatchScore, baseline: BatchScore) -> bool:
    return (score.abs_rel <= DEPTH_RATIO * baseline.abs_rel and score.rot_err_deg <= ROTATION_RATIO * baseline.rot_err_deg
            and score.trans_dir_err_deg <= TRANS_DIR_DEG)


def overfit_batch(model, batch: dict, loss_cfg, steps: int, lr: float, min_lr: float = 0.0, warmup_steps: int = 0,
                  clip_grad: float = 1.0, weight_decay: float = 0.05, betas=(0.9, 0.95), log_every: int = 0,
                  show_progress: bool = False) -> list[tuple[int, float, BatchScore]]:
    """Train `model` on `batch` alone for `steps` optimizer steps (the trainer's step: three
    modes, `three_mode_loss`, AdamW with the decay groups, the LR schedule by step, clipping).
    Returns [(step, loss, full-mode score)] every `log_every` steps and at both ends."""
    from training.losses import three_mode_loss
    from training.step import ThreeModeStep, learning_rate, param_groups

    step_module = ThreeModeStep(model.train())
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(param_groups(model, weight_decay), lr=lr, betas=tuple(betas))
    history = []
    for step in progress(range(steps + 1), desc="overfit", disable=not show_progress):
        outputs = step_module(batch["images"])
        outputs = {m: {k: v.float() for k, v in o.items() if k != "map_tokens"} for m, o in outputs.items()}
        total, _ = three_mode_loss(outputs, batch, loss_cfg)
        if step == steps or step == 0 or (log_every and step % log_every == 0):
            history.append((step, float(total.detach()), batch_scores(outputs, batch)))
        if step == steps:
            break
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(step, lr, min_lr, warmup_steps, steps)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(trainable, clip_grad or float("inf"))
        optimizer.step()
    return history


def first_batch(cfg) -> dict:
    """The first training batch of a TrainConfig's data at its first bucket, without zoom or jitter."""
    from training.data import build_train_loader
    from training.data.config import BucketConfig, DataConfig, JitterConfig

    data = DataConfig(sources=list(cfg.data.sources), buckets=BucketConfig(
        resolutions=[list(cfg.data.buckets.resolutions[0])], weights=[1.0], zoom_px=0), jitter=JitterConfig(prob=0.0))
    loader = build_train_loader(data, rank=0, world_size=1, epoch=0, batch_size=cfg.batch_size, num_workers=0,
                                seed=cfg.seed)
    return next(iter(loader))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.overfit", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", required=True, help="a YAML under configs/train/")
    parser.add_argument("overrides", nargs="*", help="key=value overrides of TrainConfig")
    parser.add_argument("--steps", type=int, default=300, help="optimizer steps on the one batch (300)")
    add_logging_args(parser)
    args = parser.parse_intermixed_args(argv)
    setup_logging(args.quiet, args.verbose)
    from slamformer.checkpoint import CheckpointError
    from training.config import TrainConfig, check_train_config
    from training.train import build_model

    try:
        cfg = load_config(TrainConfig, args.config, args.overrides)
        check_train_config(cfg)
        if args.steps < 1:
            raise ConfigError("--steps must be >= 1")
        batch = first_batch(cfg)
        model = build_model(cfg)
        base = baseline_scores(batch)
        W, H = batch["images"].shape[-1], batch["images"].shape[-2]
        log.info("batch: %s, %d views at %dx%d", batch["sequence_id"], batch["images"].shape[1], W, H)
        t0 = time.perf_counter()
        history = overfit_batch(model, batch, cfg.loss, args.steps, cfg.optim.lr, cfg.optim.min_lr,
                                warmup_steps=max(1, args.steps // 20), clip_grad=cfg.optim.clip_grad,
                                weight_decay=cfg.optim.weight_decay, betas=cfg.optim.betas,
                                log_every=max(1, args.steps // 10), show_progress=not args.quiet)
    except (ConfigError, CheckpointError) as exc:
        print(f"overfit: {exc}", file=sys.stderr)
        sys.exit(2)
    except (ValueError, OSError) as exc:
        print(f"overfit: {type(exc).__name__}: {exc}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("overfit: interrupted", file=sys.stderr)
        sys.exit(130)
    print(f"{'step':>6} {'loss':>10} {'AbsRel':>8} {'rot deg':>8} {'tdir deg':>9}")
    print(f"{'floor':>6} {'':>10} {base.abs_rel:8.4f} {base.rot_err_deg:8.3f} {base.trans_dir_err_deg:9.2f}"
          "   (constant depth, identity poses)")
    for step, loss, s in history:
        print(f"{step:6d} {loss:10.4g} {s.abs_rel:8.4f} {s.rot_err_deg:8.3f} {s.trans_dir_err_deg:9.2f}")
    final = history[-1][2]
    ok = is_overfit(final, base)
    print(f"overfit: {'yes' if ok else 'NO'} after {args.steps} steps in {time.perf_counter() - t0:.0f} s: AbsRel "
          f"{final.abs_rel / base.abs_rel:.2f} x constant (<= {DEPTH_RATIO}), rotation "
          f"{final.rot_err_deg / max(base.rot_err_deg, 1e-12):.2f} x identity (<= {ROTATION_RATIO}), "
          f"translation direction {final.trans_dir_err_deg:.1f} deg (<= {TRANS_DIR_DEG:.0f})")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
