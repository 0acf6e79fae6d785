"""A floor above constant depth: one fixed depth map for every view (no network).

    .venv/bin/python benchmarks/depth_prior.py [config=configs/train/tiny.yaml] [key=value ...]

The map is the per-pixel mean of log(depth / the view's median depth) over the training views
of a train config's data (its first source, its first bucket's resolution); it is scored on the
views the trainer validates on (its first validation source, through the trainer's validation
loader config: no zoom, no jitter, val.seed) with the trainer's own depth metric (`training.validation.
depth_metrics`: AbsRel after a per-view median scale fit), beside constant depth of the same views.
A model whose depth scores no better than this map has learned where depth lies in a picture on
average (the floor near the bottom, walls in the middle), not depth from the image.

Every other key=value is a `TrainConfig` override (e.g. the demo's dataset and resolution:
`data.sources.0.paths=[outputs/demo/dataset] val.sources.0.paths=[outputs/demo/dataset]
data.buckets.resolutions=[[112,84]] data.buckets.weights=[1.0] val.resolution=[112,84]
data.sources.0.num_views=6 val.sources.0.num_views=6 val_samples=12`: the views of the README's
table of demo trainings). `train_samples=N` / `val_samples=N` set how many samples of the
training / validation sources are drawn (default 400 / 40). Results: `benchmarks/results/
depth_prior.json` and `.md` (`results=NAME` for another name).
"""
from __future__ import annotations

import copy
import platform
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from slamformer.core.config import ConfigError, load_config  # noqa: E402
from slamformer.core.io import atomic_write_json, atomic_write_text  # noqa: E402
from training.config import TrainConfig  # noqa: E402
from training.data.loader import build_train_loader  # noqa: E402
from training.validation import depth_metrics, val_data_config  # noqa: E402


def mean_log_depth_map(data_cfg) -> torch.Tensor:
    """(H, W) exp of the per-pixel mean of log(depth / median) over the loader's views."""
    total, count = None, None
    for batch in build_train_loader(data_cfg, epoch=0, seed=0):
        depth, valid = batch["depth"].flatten(0, 1), batch["valid"].flatten(0, 1)
        for d, v in zip(depth, valid):
            if not v.any():
                continue
            log_rel = torch.where(v, torch.log(d.clamp_min(1e-8) / d[v].median()), torch.zeros_like(d))
            total = log_rel if total is None else total + log_rel
            count = v.double() if count is None else count + v.double()
    if total is None:
        raise SystemExit("depth_prior: the training sources gave no valid depth")
    return torch.exp(total / count.clamp_min(1)).float()


OWN_KEYS = ("config", "train_samples", "val_samples", "results")


def parse_args(argv: list[str]) -> tuple[dict, list[str]]:
    """The script's own keys (OWN_KEYS) and the TrainConfig overrides (every other key=value)."""
    bad = [a for a in argv if "=" not in a]
    if bad:
        raise SystemExit(f"depth_prior: arguments are key=value, not {bad}")
    own = {k: v for k, v in (a.split("=", 1) for a in argv) if k in OWN_KEYS}
    overrides = [a for a in argv if a.split("=", 1)[0] not in OWN_KEYS]
    for key in ("train_samples", "val_samples"):
        if key in own:
            if not own[key].isdigit() or int(own[key]) < 1:
                raise SystemExit(f"depth_prior: {key} must be a positive integer, not {own[key]!r}")
            own[key] = int(own[key])
    return own, overrides


def main(argv: list[str]) -> None:
    own, overrides = parse_args(argv)
    config = own.get("config", "configs/train/tiny.yaml")
    train_samples = own.get("train_samples", 400)
    val_samples = own.get("val_samples", 40)
    results = own.get("results", "depth_prior")
    try:
        cfg = load_config(TrainConfig, str(ROOT / config) if not Path(config).is_absolute() else config,
                          overrides + [f"data.sources.0.samples_per_epoch={train_samples}"])
    except (ConfigError, OSError) as exc:
        raise SystemExit(f"depth_prior: {exc}")
    if not cfg.data.sources or not cfg.val.sources:
        raise SystemExit(f"depth_prior: {config} needs data.sources and val.sources")
    # The map: the first training source at the first bucket's resolution (one map size), with
    # the training views' zoom and jitter (jitter leaves depth alone).
    data = copy.deepcopy(cfg.data)
    data.sources = data.sources[:1]
    data.buckets.resolutions, data.buckets.weights = data.buckets.resolutions[:1], [1.0]
    prior = mean_log_depth_map(data)
    # Scored on the views the trainer validates on (its own validation loader's config: the
    # validation resolution, no zoom, no jitter, val.seed), the first validation source.
    cfg.val.sources = cfg.val.sources[:1]
    cfg.val.sources[0].samples_per_epoch = val_samples
    val_data = val_data_config(cfg)
    ours, const = [], []
    for batch in build_train_loader(val_data, epoch=0, seed=cfg.val.seed):
        depth, valid = batch["depth"], batch["valid"]
        if depth.shape[-2:] != prior.shape:
            raise SystemExit(f"depth_prior: validation views are {tuple(depth.shape[-2:])}, the map {tuple(prior.shape)}: "
                             "give both one resolution (data.buckets.resolutions, val.resolution)")
        ours.append(depth_metrics(prior.expand_as(depth), depth, valid)["abs_rel"].flatten())
        const.append(depth_metrics(torch.ones_like(depth), depth, valid)["abs_rel"].flatten())
    ours_v, const_v = torch.cat(ours).nanmean().item(), torch.cat(const).nanmean().item()
    out = {"config": config, "overrides": overrides, "train_samples": train_samples, "val_samples": val_samples,
           "views": int(torch.cat(ours).isfinite().sum()), "resolution_hw": list(prior.shape),
           "abs_rel_fixed_map": ours_v, "abs_rel_constant": const_v, "ratio": ours_v / const_v,
           "machine": f"{platform.machine()}, {torch.get_num_threads()} threads"}
    res = ROOT / "benchmarks" / "results"
    res.mkdir(parents=True, exist_ok=True)
    atomic_write_json(res / f"{results}.json", out)
    atomic_write_text(res / f"{results}.md", (
        f"# A fixed depth map against constant depth ({out['machine']})\n\n"
        f"`benchmarks/depth_prior.py config={config} {' '.join(overrides)}`\n\n"
        f"Map: per-pixel mean log(depth / median) of {train_samples} training samples; scored on {out['views']} "
        f"validation views ({val_samples} samples) at {prior.shape[1]}x{prior.shape[0]}, AbsRel after the "
        "per-view median scale fit.\n\n"
        "| predictor | AbsRel | / constant |\n|---|---|---|\n"
        f"| constant depth | {const_v:.4f} | 1.00 |\n| fixed mean map | {ours_v:.4f} | {ours_v / const_v:.2f} |\n"))
    print(f"depth_prior: fixed map AbsRel {ours_v:.4f} vs constant {const_v:.4f} ({ours_v / const_v:.2f} x) "
          f"on {out['views']} views -> {res / (results + '.md')}")


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except KeyboardInterrupt:
        raise SystemExit("depth_prior: interrupted (nothing written)")
    except (ValueError, OSError) as exc:   # a source that is not a dataset folder, a bad shard
        raise SystemExit(f"depth_prior: {exc}")
