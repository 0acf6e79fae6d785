"""The main job end to end on the embedded default, as a newcomer's first command (`make demo`).

Stages, each the CLI a user would type (so the demo exercises exactly those):
  1. `python -m datagen generate`: procedural multi-room scenes -> perturbed RGB-D keyframe
     sequences as WebDataset shards (resumes: a rerun keeps finished sequences);
  2. `python -m datagen validate`: schema, rotations, depth ranges, reprojection consistency;
  3. `python -m datagen inspect`: manifest summary, top-down maps and contact sheets (PNG);
  4. one training batch from the shard reader (views, one resolution bucket, augmentation) fed
     through the tiny SLAM-Former's three modes chained as a training iteration does, and the
     streaming frontend/backend over the same views, checked against the batched passes;
  5. `python -m training.train --config configs/train/tiny.yaml`: a short run from random
     weights on the generated sequences, whole sequences (*_001) held out for validation; the
     loss curve is copied next to the inspect pictures;
  6. `python -m training.evaluate` on a held-out sequence, with the run's initial (random)
     weights and with the trained ones: ATE and Chamfer before and after training.
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import List

from slamformer.core.config import ConfigError, load_config, save_config
from slamformer.core.logs import add_logging_args, setup_logging

log = logging.getLogger(__name__)


@dataclass
class DemoConfig:
    out: str = "outputs/demo"
    datagen_config: str = "configs/datagen/procedural.yaml"
    datagen_overrides: List[str] = field(default_factory=list)
    workers: int = 2
    model_size: str = "tiny"
    num_views: int = 8
    resolution: List[int] = field(default_factory=lambda: [224, 168])  # W, H (multiples of 14)
    seed: int = 0
    # the training stage: configs/train/tiny.yaml shrunk to a demo (the dataset paths are set here)
    train_config: str = "configs/train/tiny.yaml"
    train_steps: int = 100
    train_resolution: List[int] = field(default_factory=lambda: [112, 84])  # W, H
    train_views: int = 6
    train_overrides: List[str] = field(default_factory=list)
    eval_sequences: int = 1          # held-out sequences scored by SLAM before and after training
    eval_frames: int = 80            # their first frames (0 = all): the demo stays short


def _run(stage: str, args: list[str], quiet: bool) -> float:
    cmd = [sys.executable, "-m", *args] + (["--quiet"] if quiet else [])
    log.info("[%s] %s", stage, " ".join(cmd[1:]))
    t0 = time.perf_counter()
    result = subprocess.run(cmd)
    if result.returncode != 0:
        raise SystemExit(f"demo: stage '{stage}' failed (exit {result.returncode}): {' '.join(cmd[1:])}")
    return time.perf_counter() - t0


def model_stage(cfg: DemoConfig, dataset: Path) -> dict:
    """One reader batch through the three chained modes and the streaming API."""
    import torch

    from slamformer import Backend, Frontend, SLAMFormer
    from slamformer.model import full_mode_input
    from training.data import build_train_loader
    from training.data.config import BucketConfig, DataConfig, SourceConfig

    torch.manual_seed(cfg.seed)
    data_cfg = DataConfig(
        sources=[SourceConfig(name="procedural", paths=[str(dataset)], num_views=cfg.num_views, max_interval=4,
                              samples_per_epoch=1)],
        buckets=BucketConfig(resolutions=[list(cfg.resolution)], weights=[1.0], zoom_px=8),
    )
    loader = build_train_loader(data_cfg, rank=0, world_size=1, epoch=0, batch_size=1, num_workers=0, seed=cfg.seed)
    batch = next(iter(loader))
    images = batch["images"]
    B, N, _, H, W = images.shape
    log.info("[model] batch from %s: %s, %d views of %dx%d, valid depth %.0f%%", batch["sequence_id"][0],
             batch["source"][0], N, W, H, 100 * batch["valid"].float().mean().item())

    model = SLAMFormer(cfg.model_size).eval()
    timings = {}
    with torch.no_grad():
        t0 = time.perf_counter()
        out1 = model(images, mode="causal")
        out2 = model(images, mode="mixed", map_tokens=out1["map_tokens"])
        out3 = model(mode="full", map_tokens=full_mode_input(out1["map_tokens"], out2["map_tokens"]), image_size=(H, W))
        timings["three_modes_s"] = time.perf_counter() - t0

        # Streaming: init on two keyframes, then one at a time with the KV cache, then a backend
        # pass whose cache replaces the frontend's.
        t0 = time.perf_counter()
        frontend, backend = Frontend(model), Backend(model)
        out, cache = frontend.init(images[:, :2])
        poses = [out["camera_poses"]]
        for i in range(2, N):
            out, cache = frontend.step(images[:, i:i + 1], cache)
            poses.append(out["camera_poses"])
        stream_poses = torch.cat(poses, dim=1)
        back_out, cache = backend(out1["map_tokens"], (H, W))
        timings["streaming_s"] = time.perf_counter() - t0
        full_ref = model(mode="full", map_tokens=out1["map_tokens"], image_size=(H, W))
    frontend_vs_causal = (stream_poses - out1["camera_poses"]).abs().max().item()
    backend_vs_full = (back_out["points"] - full_ref["points"]).abs().max().item()
    if frontend_vs_causal > 1e-4 or backend_vs_full > 1e-4:
        raise SystemExit(f"demo: streaming disagrees with the batched passes (poses {frontend_vs_causal:.2e}, "
                         f"points {backend_vs_full:.2e})")
    shapes = {k: tuple(v.shape) for k, v in out3.items()}
    log.info("[model] %s SLAM-Former, three modes in %.2f s; outputs %s", cfg.model_size, timings["three_modes_s"], shapes)
    log.info("[model] streaming frontend vs batched causal: max pose difference %.2e; backend vs batched full: "
             "max point difference %.2e (%d keyframes in the cache)", frontend_vs_causal, backend_vs_full, cache.num_frames)
    return {"shapes": shapes, "frontend_vs_causal": frontend_vs_causal, "backend_vs_full": backend_vs_full, **timings}


def train_stage_args(cfg: DemoConfig, dataset: Path, run_dir: Path) -> list[str]:
    """`python -m training.train` arguments of the demo's training stage."""
    W, H = cfg.train_resolution
    return ["training.train", "--config", cfg.train_config, f"out={run_dir}", f"seed={cfg.seed}",
            f"data.sources.0.paths=[{dataset}]", f"val.sources.0.paths=[{dataset}]", f"max_steps={cfg.train_steps}",
            f"model.size={cfg.model_size}", f"data.buckets.resolutions=[[{W},{H}]]", "data.buckets.weights=[1.0]",
            f"val.resolution=[{W},{H}]", f"data.sources.0.num_views={cfg.train_views}",
            f"val.sources.0.num_views={cfg.train_views}", *cfg.train_overrides]


def write_initial_weights(train_args: list[str], path: Path) -> Path:
    """The training run's initial weights (the trainer's own `build_model` on its config), so
    the 'before' evaluation scores exactly what training started from."""
    from slamformer.checkpoint import save_model
    from training.config import TrainConfig
    from training.train import build_model

    i = train_args.index("--config")
    train_cfg = load_config(TrainConfig, train_args[i + 1], train_args[i + 2:])
    save_model(build_model(train_cfg), path)
    return path


def floors_verdict(val: dict, slam_after: dict) -> str:
    """Which held-out scores beat their trivial floors, said from the numbers (never assumed)."""
    checks = []
    if val:
        checks.append(("depth", val["val/full/abs_rel"] < val["val/baseline/abs_rel"]))
        checks.append(("rotation", val["val/full/rot_err_deg"] < val["val/baseline/rot_err_deg"]))
    if slam_after.get("ate_ratio") is not None:
        checks.append(("the SLAM trajectory", slam_after["ate_ratio"] < 1.0))
    beat = [name for name, ok in checks if ok]
    miss = [name for name, ok in checks if not ok]
    text = f"beats its floor: {', '.join(beat) or 'nothing'}"
    if miss:
        text += f"; not yet: {', '.join(miss)}"
    return (f"({text}. A few CPU minutes of a tiny model; benchmarks/learning.py is the longer run, "
            "README 'What a healthy run looks like')")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m training.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/demo.yaml")
    parser.add_argument("overrides", nargs="*", help="key=value overrides of DemoConfig")
    add_logging_args(parser)
    args = parser.parse_intermixed_args(argv)  # flags may sit between the overrides
    setup_logging(args.quiet, args.verbose)
    try:
        cfg = load_config(DemoConfig, args.config, args.overrides)
    except ConfigError as exc:
        raise SystemExit(f"demo: {exc}")
    out = Path(cfg.out)
    dataset = out / "dataset"
    save_config(cfg, out / "demo_config.yaml")
    t_start = time.perf_counter()
    took = {}
    took["generate"] = _run("generate", ["datagen", "generate", "--config", cfg.datagen_config, f"out={dataset}",
                                         "--workers", str(cfg.workers), *cfg.datagen_overrides], args.quiet)
    took["validate"] = _run("validate", ["datagen", "validate", str(dataset)], args.quiet)
    took["inspect"] = _run("inspect", ["datagen", "inspect", str(dataset)], args.quiet)
    t0 = time.perf_counter()
    model_stage(cfg, dataset)
    took["model"] = time.perf_counter() - t0

    from datagen.shards import read_manifest

    manifest = read_manifest(dataset)
    run_dir = out / "train"
    train_args = train_stage_args(cfg, dataset, run_dir)
    took["train"] = _run("train", train_args, args.quiet)
    curve = dataset / "inspect" / "loss_curve.png"
    shutil.copyfile(run_dir / "loss_curve.png", curve)
    train_summary = json.loads((run_dir / "summary.json").read_text())

    held_out = [s["id"] for s in manifest["sequences"] if s["id"].endswith("_001")][: cfg.eval_sequences]
    if not held_out:
        raise SystemExit("demo: no held-out sequence (*_001) to evaluate: generate 2 trajectories per scene")
    init = write_initial_weights(train_args, run_dir / "init.safetensors")
    evals = {}
    t0 = time.perf_counter()
    for name, ckpt in (("before", init), ("after", run_dir / "model.safetensors")):
        eval_dir = out / f"eval_{name}"
        _run(f"evaluate {name}", ["training.evaluate", "--checkpoint", str(ckpt), "--dataset", str(dataset),
                                   "--out", str(eval_dir), "keyframes=dataset", f"slam.image_width={cfg.train_resolution[0]}",
                                   f"slam.max_frames={cfg.eval_frames}", "frontend_only=false",
                                   "num_points=20000", "gt_points_per_keyframe=2000",  # not NICER-SLAM's 200k: a demo
                                   f"sequences=[{','.join(held_out)}]"], args.quiet)
        evals[name] = json.loads((eval_dir / "results.json").read_text())["mean"]
    took["evaluate"] = time.perf_counter() - t0
    pngs = sorted(p.relative_to(out) for p in (dataset / "inspect").glob("*.png")) if (dataset / "inspect").is_dir() else []
    print(f"\ndemo: done in {time.perf_counter() - t_start:.0f} s "
          f"({', '.join(f'{k} {v:.0f} s' for k, v in took.items())})")
    print(f"  dataset   {dataset}: {manifest['totals']['sequences']} sequences, {manifest['totals']['frames']} keyframes, "
          f"{manifest['totals']['shards']} shards, {len(manifest.get('skipped', []))} sequences skipped; validate passed")
    print(f"  pictures  {len(pngs)} PNGs under {dataset / 'inspect'} (maps of trajectories, RGB/depth contact sheets)")
    print(f"  model     {cfg.model_size} SLAM-Former ran causal -> mixed -> full on a reader batch, and the streaming "
          "frontend/backend matched the batched passes")
    print(f"  training  {train_summary['steps']} steps of the tiny model: loss {train_summary['first_loss']:.4g} -> "
          f"{train_summary['last_loss']:.4g}; weights {run_dir / 'model.safetensors'}, curve {curve}")
    fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    val = train_summary.get("validation") or {}
    if val:
        ratio = val["val/full/abs_rel"] / val["val/baseline/abs_rel"]
        print(f"  held-out  depth AbsRel {val['val/full/abs_rel']:.3f} vs {val['val/baseline/abs_rel']:.3f} for a constant "
              f"depth map ({ratio:.2f} x; {'beats' if ratio < 1 else 'does not beat'} it), delta1 "
              f"{val['val/full/delta1']:.3f} vs {val['val/baseline/delta1']:.3f}; rotation {val['val/full/rot_err_deg']:.2f} "
              f"vs {val['val/baseline/rot_err_deg']:.2f} deg for identity poses, translation direction "
              f"{val['val/full/trans_dir_err_deg']:.1f} vs 90 deg (random) [{', '.join(held_out[:1])} and the other *_001 views]")
    print(f"  SLAM      held-out {', '.join(held_out)}: ATE {fmt(evals['before']['ate_rmse_m'])} -> "
          f"{fmt(evals['after']['ate_rmse_m'])} m (a camera that never moves: {fmt(evals['after']['static_ate_rmse_m'])} m), "
          f"Chamfer {fmt(evals['before']['chamfer_m'])} -> {fmt(evals['after']['chamfer_m'])} m "
          f"(random weights -> trained; {out / 'eval_after' / 'results.md'})")
    print("            " + floors_verdict(val, evals["after"]))
    print(f"  config    {out / 'demo_config.yaml'}")


if __name__ == "__main__":
    main()
