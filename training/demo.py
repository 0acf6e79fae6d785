"""The main job end to end on the embedded default, as a newcomer's first command (`make demo`).

Stages, each the CLI a user would type (so the demo exercises exactly those):
  1. `python -m datagen generate`: procedural multi-room scenes -> perturbed RGB-D keyframe
     sequences as WebDataset shards (resumes: a rerun keeps finished sequences);
  2. `python -m datagen validate`: schema, rotations, depth ranges, reprojection consistency;
  3. `python -m datagen inspect`: manifest summary, top-down maps and contact sheets (PNG);
  4. one training batch from the shard reader (views, one resolution bucket, augmentation) fed
     through the tiny SLAM-Former's three modes chained as a training iteration does, and the
     streaming frontend/backend over the same views, checked against the batched passes.
The model has random weights here: stage 4 shows the data and model fit together, not accuracy.
"""
from __future__ import annotations

import argparse
import logging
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
    pngs = sorted(p.relative_to(out) for p in (dataset / "inspect").glob("*.png")) if (dataset / "inspect").is_dir() else []
    print(f"\ndemo: done in {time.perf_counter() - t_start:.0f} s "
          f"({', '.join(f'{k} {v:.0f} s' for k, v in took.items())})")
    print(f"  dataset   {dataset}: {manifest['totals']['sequences']} sequences, {manifest['totals']['frames']} keyframes, "
          f"{manifest['totals']['shards']} shards, {len(manifest.get('skipped', []))} scenes skipped; validate passed")
    print(f"  pictures  {len(pngs)} PNGs under {dataset / 'inspect'} (maps of trajectories, RGB/depth contact sheets)")
    print(f"  model     {cfg.model_size} SLAM-Former ran causal -> mixed -> full on a reader batch, and the streaming "
          "frontend/backend matched the batched passes")
    print(f"  config    {out / 'demo_config.yaml'}")


if __name__ == "__main__":
    main()
