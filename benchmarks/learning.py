"""Does training learn? Pretraining from random weights and fine-tuning on a new domain, scored
on data never trained on, beside the trivial baselines of the same views.

    .venv/bin/python benchmarks/learning.py out=DIR                       # CPU: tiny, ~1 hour on 2 cores
    .venv/bin/python benchmarks/learning.py out=DIR size=small width=224 height=168 pretrain_steps=6000   # a GPU

Stages (each the CLI a user types; a rerun resumes every one of them):
1. data: `datagen generate` of procedural scenes of every preset for pretraining (scene seed 0)
   and of other scenes (scene seed 1000, never trained on) for scoring; and a second domain the
   way a user brings one: procedural scenes rendered with another camera (60 deg field of view
   instead of 90, 192x144 instead of 160x120) and another look (no baked lighting), exported to
   the plain-folder layout (rgb/, depth/ in millimetres, poses.txt, intrinsics.txt) and
   converted with `python -m training.data.convert --dataset folder` into `domain` and
   `domain_val` (whole sequences apart);
2. pretrain: `python -m training.train --config configs/train/tiny.yaml` from random weights on
   the pretraining scenes -> `DIR/pretrain/model.safetensors`;
3. fine-tune: `python -m training.train --config configs/train/finetune.yaml init=...` from
   that checkpoint on the domain mixed with synthetic data (the recipe's mix), shrunk to CPU
   sizes -> `DIR/finetune/model.safetensors`; and the same with LoRA adapters only
   (`model.lora.rank`, same data, same steps, the adapters' own learning rate) ->
   `DIR/finetune_lora/model.safetensors` (merged), compared side by side: held-out scores,
   trainable parameters, time and peak memory;
4. scores of the random init, the pretrained and the fine-tuned weights on the held-out scenes
   and on the domain's held-out sequences: full-mode depth AbsRel / delta1 (per-view median
   scale), relative rotation and translation-direction errors over all view pairs, each beside
   the constant-depth / identity-pose value of the same views; and SLAM on held-out sequences
   (`training.evaluate`, the dataset's keyframes, Sim(3)): ATE beside the never-moving camera's.

Results: `benchmarks/results/learning.json` and `.md`, curves `learning_curves.png` (validation
metrics and their baselines against the step, both stages).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from slamformer.core.config import load_config  # noqa: E402
from slamformer.core.io import atomic_write_json, atomic_write_text  # noqa: E402
from slamformer.core.logs import add_logging_args, setup_logging  # noqa: E402

log = logging.getLogger("benchmarks.learning")
RESULTS = ROOT / "benchmarks" / "results"

# Issue 21's targets on the held-out scenes, as fractions of the trivial baselines' values.
TARGETS = {"abs_rel": 0.6, "rot_err_deg": 0.6, "ate_rmse_m": 0.5}


@dataclass
class LearningConfig:
    out: str = "outputs/learning"
    size: str = "tiny"
    width: int = 112                 # training and scoring resolution (multiples of 14)
    height: int = 84
    views: int = 6
    pretrain_scenes: int = 8         # all four presets, 2 scenes each (scene seed 0)
    heldout_scenes: int = 4          # scene seed 1000: never trained on
    domain_scenes: int = 6           # scene seed 2000, the second camera and look
    domain_val_scenes: int = 2       # of those, whole scenes held out
    pretrain_steps: int = 1000
    pretrain_lr: float = 1e-3
    finetune_steps: int = 200
    finetune_lr: float = 3e-4
    lora_rank: int = 8               # the LoRA fine-tune: adapters on the decoder's and the heads' blocks
    lora_alpha: float = 16.0
    lora_lr: float = 1e-3            # adapters start at zero and are few: the usual higher LoRA rate
    eval_every: int = 200
    slam_frames: int = 120           # first frames of each held-out sequence scored by SLAM (0 = all)
    score_samples: int = 8           # view draws per held-out source for the depth / pose scores
    workers: int = 2
    pretrained: str = ""             # fine-tune this checkpoint instead of pretraining (stage 2 skipped, still scored)
    results: str = "learning"        # benchmarks/results/<results>.json / .md / _curves.png


def sh(stage: str, args: list[str], env: dict | None = None) -> None:
    cmd = [sys.executable, "-m", *args]
    log.info("[%s] %s", stage, " ".join(args))
    result = subprocess.run(cmd, cwd=ROOT, env={**os.environ, **(env or {})})
    if result.returncode != 0:
        raise SystemExit(f"learning: stage {stage} failed (exit {result.returncode}): {' '.join(args)}")


# ---------------------------------------------------------------- data
def export_folder_layout(dataset: Path, out: Path, sequence_ids: list[str]) -> None:
    """Write generated sequences in the plain-folder layout (what a user's capture looks like):
    SEQ/rgb/<stem>.png, SEQ/depth/<stem>.png (uint16 mm), SEQ/poses.txt, SEQ/intrinsics.txt."""
    import cv2
    import numpy as np

    from datagen.shards import decode_sample, iter_shard, read_manifest

    manifest = read_manifest(dataset)
    wanted = {s["id"]: s for s in manifest["sequences"] if s["id"] in sequence_ids}
    for shard in sorted({s["shard"] for s in wanted.values()}):
        for sample in iter_shard(dataset / "shards" / shard):
            f = decode_sample(sample)
            if f.sequence_id not in wanted:
                continue
            seq = out / f.sequence_id
            (seq / "rgb").mkdir(parents=True, exist_ok=True)
            (seq / "depth").mkdir(parents=True, exist_ok=True)
            stem = f"{f.frame_index:06d}"
            cv2.imwrite(str(seq / "rgb" / f"{stem}.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
            mm = np.clip(np.rint(f.depth_m * 1000.0), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(seq / "depth" / f"{stem}.png"), mm)
            with open(seq / "poses.txt", "a") as fh:
                fh.write(stem + " " + " ".join(f"{v:.9f}" for v in f.cam2world[:3].ravel()) + "\n")
            with open(seq / "intrinsics.txt", "a") as fh:
                fh.write(f"{stem} {f.K[0, 0]:.6f} {f.K[1, 1]:.6f} {f.K[0, 2]:.6f} {f.K[1, 2]:.6f}\n")


def make_data(cfg: LearningConfig, data: Path) -> dict[str, Path]:
    gen = ["datagen", "generate", "--config", "configs/datagen/procedural.yaml", "--workers", str(cfg.workers), "--quiet"]
    paths = {"pretrain": data / "pretrain", "heldout": data / "heldout", "domain": data / "domain",
             "domain_val": data / "domain_val"}
    sh("data pretrain", gen + [f"out={paths['pretrain']}", f"scenes.count={cfg.pretrain_scenes}", "scenes.seed=0", "seed=0"])
    sh("data heldout", gen + [f"out={paths['heldout']}", f"scenes.count={cfg.heldout_scenes}", "scenes.seed=1000",
                              "seed=1000", "trajectories_per_scene=1"])
    raw = data / "domain_generated"
    sh("data domain", gen + [f"out={raw}", f"scenes.count={cfg.domain_scenes}", "scenes.seed=2000", "seed=2000",
                             "trajectories_per_scene=1", "render.hfov_deg=60", "render.width=192", "render.height=144",
                             "scenes.params={lighting: false}"])
    from datagen.shards import read_manifest

    ids = sorted(s["id"] for s in read_manifest(raw)["sequences"])
    val_scenes = sorted({s.rsplit("_", 1)[0] for s in ids})[-cfg.domain_val_scenes:]
    split = {"domain": [s for s in ids if s.rsplit("_", 1)[0] not in val_scenes],
             "domain_val": [s for s in ids if s.rsplit("_", 1)[0] in val_scenes]}
    for name, seqs in split.items():
        folder = data / f"{name}_folder"
        if not (paths[name] / "manifest.json").is_file():
            if not folder.is_dir():
                tmp = data / f".{name}_folder.tmp"
                import shutil

                shutil.rmtree(tmp, ignore_errors=True)
                export_folder_layout(raw, tmp, seqs)
                os.replace(tmp, folder)
        sh(f"convert {name}", ["training.data.convert", "--dataset", "folder", "--root", str(folder),
                               "--out", str(paths[name])])
    return paths


# ---------------------------------------------------------------- training
def common_train_args(cfg: LearningConfig) -> list[str]:
    W, H = cfg.width, cfg.height
    return [f"model.size={cfg.size}", f"data.buckets.resolutions=[[{W},{H}]]", "data.buckets.weights=[1.0]",
            f"val.resolution=[{W},{H}]", f"eval_every={cfg.eval_every}", f"save_every={cfg.eval_every}",
            "num_workers=1", "--quiet"]


def pretrain(cfg: LearningConfig, paths: dict, run: Path) -> None:
    sh("pretrain", ["training.train", "--config", "configs/train/tiny.yaml", f"out={run}",
                    f"data.sources.0.paths=[{paths['pretrain']}]", "data.sources.0.exclude_sequences=[]",
                    "data.sources.0.samples_per_epoch=200", f"data.sources.0.num_views={cfg.views}",
                    f"val.sources.0.paths=[{paths['heldout']}]", "val.sources.0.sequences=[]",
                    f"val.sources.0.num_views={cfg.views}", f"val.sources.0.samples_per_epoch={cfg.score_samples}",
                    f"max_steps={cfg.pretrain_steps}", f"optim.lr={cfg.pretrain_lr}", "optim.warmup_epochs=0.5",
                    *common_train_args(cfg)])


def from_scratch_loss() -> dict:
    """The loss keys configs/train/tiny.yaml sets (its departures from the published loss)."""
    import yaml

    return yaml.safe_load((ROOT / "configs/train/tiny.yaml").read_text())["loss"]


def finetune(cfg: LearningConfig, paths: dict, init: Path, run: Path, lora: bool = False) -> None:
    """configs/train/finetune.yaml (domain 800 : synthetic 200 per epoch, val.at_start) at CPU
    sizes: the resolution, views, steps, no bf16, no checkpointing, one worker; with the loss
    settings the checkpoint was pretrained with. `lora`: adapters only, at `lora_lr`."""
    lr = cfg.lora_lr if lora else cfg.finetune_lr
    extra = [f"model.lora.rank={cfg.lora_rank}", f"model.lora.alpha={cfg.lora_alpha}"] if lora else []
    sh("finetune_lora" if lora else "finetune", ["training.train", "--config", "configs/train/finetune.yaml", f"out={run}", f"init={init}",
                    f"data_root={paths['domain'].parent}", f"data.sources.1.paths=[{paths['pretrain']}]",
                    f"data.sources.0.num_views={cfg.views}", f"data.sources.1.num_views={cfg.views}",
                    f"val.sources.0.num_views={cfg.views}", f"val.sources.0.samples_per_epoch={cfg.score_samples}",
                    # the pretrained checkpoint's loss settings (tiny.yaml: its confidence head outputs log sigma)
                    *[f"loss.{k}={v}" for k, v in from_scratch_loss().items()],
                    "mixed_precision=no", "model.grad_checkpointing=false", "data.buckets.zoom_px=8",
                    f"max_steps={cfg.finetune_steps}", f"optim.lr={lr}", "optim.min_lr=1e-6",
                    *extra, *common_train_args(cfg)])


# ---------------------------------------------------------------- scoring
def score_views(checkpoint: Path | None, dataset: Path, cfg: LearningConfig) -> dict:
    """Full-mode depth and pose metrics on `score_samples` draws of the dataset's sequences
    (the validation loader: fixed seed, no zoom, no jitter), and the baselines of the same views."""
    import torch
    from accelerate import Accelerator

    from slamformer import load_pretrained
    from slamformer.model import SLAMFormer
    from training.config import TrainConfig
    from training.data.config import SourceConfig
    from training.step import ThreeModeStep
    from training.validation import build_val_loader, validate

    tc = TrainConfig()
    tc.val.sources = [SourceConfig(name="score", paths=[str(dataset)], samples_per_epoch=cfg.score_samples,
                                   num_views=cfg.views, max_interval=3)]
    tc.val.resolution = [cfg.width, cfg.height]
    if checkpoint is None:
        torch.manual_seed(0)
        model = SLAMFormer(cfg.size, conv_point_head=True, init_std=0.0)  # tiny.yaml's architecture and init
    else:
        model, _ = load_pretrained(str(checkpoint))
    accelerator = Accelerator(cpu=not torch.cuda.is_available())
    r = validate(ThreeModeStep(model.to(accelerator.device)), build_val_loader(tc, 0, 1), tc, accelerator)
    keys = ("abs_rel", "delta1", "rot_err_deg", "trans_dir_err_deg")
    return {**{k: r[f"val/full/{k}"] for k in keys}, **{f"baseline_{k}": r[f"val/baseline/{k}"] for k in keys}}


def score_slam(checkpoint: Path, dataset: Path, cfg: LearningConfig, out: Path) -> dict:
    from slamformer import load_pretrained
    from training.evaluation import EvalConfig, evaluate_sequences

    model, _ = load_pretrained(str(checkpoint))
    ec = EvalConfig(keyframes="dataset", frontend_only=False, num_points=20_000, gt_points_per_keyframe=2_000)
    ec.slam.image_width = cfg.width
    ec.slam.max_frames = cfg.slam_frames
    mean = evaluate_sequences(model.eval(), dataset, None, ec, out)["mean"]
    return {k: mean[k] for k in ("ate_rmse_m", "static_ate_rmse_m", "ate_ratio", "chamfer_m", "sequences_scored")}


def curves_png(runs: dict[str, Path], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from training.curves import read_metrics

    panels = (("abs_rel", "depth AbsRel"), ("rot_err_deg", "rotation error (deg)"),
              ("trans_dir_err_deg", "translation direction (deg)"), ("loss", "train loss (full mode, depth term)"))
    fig, axes = plt.subplots(len(runs), len(panels), figsize=(16, 3.6 * len(runs)), squeeze=False)
    for row, (name, run) in enumerate(runs.items()):
        recs = read_metrics(run / "metrics.jsonl")
        val = [r for r in recs if r.get("kind") == "val"]
        train = [r for r in recs if r.get("kind") == "train" and "loss/full/depth" in r]
        for col, (key, label) in enumerate(panels):
            ax = axes[row][col]
            if key == "loss":
                ax.plot([r["step"] for r in train], [r["loss/full/depth"] for r in train], color="tab:brown", alpha=0.6)
                ax.set_yscale("log")
            else:
                ax.plot([r["step"] for r in val], [r[f"val/full/{key}"] for r in val], "o-", label="model")
                ax.plot([r["step"] for r in val], [r[f"val/baseline/{key}"] for r in val], "k--",
                        label="constant depth" if key == "abs_rel" else "identity poses")
                ax.legend(fontsize=8)
            ax.set_title(f"{name}: {label}", fontsize=9)
            ax.set_xlabel("step")
            ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def markdown(res: dict) -> str:
    lines = [f"# Learning benchmark ({res['config']['size']}, {res['config']['width']}x{res['config']['height']}, "
             f"{res['config']['views']} views, {res['machine']})", "",
             "Every score is on data the weights never saw, beside the trivial predictor of the same views "
             "(constant depth after the same per-view median scale fit; identity poses, whose translation direction "
             "is undefined: 90 deg; a camera that never moves, Sim(3)-aligned like the estimate).", ""]
    if res["config"].get("pretrained"):
        lines += [f"The fine-tunes start from `{res['config']['pretrained']}` (given; no pretraining in this run).", ""]
    for where, label in (("heldout", "held-out procedural scenes (scene seed 1000)"),
                         ("domain_val", "the new domain's held-out sequences")):
        lines += [f"## On {label}", "", "| weights | AbsRel | constant | ratio | delta1 | rot (deg) | identity | ratio | "
                  "t dir (deg) | SLAM ATE (m) | static (m) | ratio |", "|---|" + "---|" * 12]
        for name in ("random", "pretrain", "finetune", "finetune_lora"):
            s = res["scores"].get(name, {}).get(where)
            if not s:
                continue
            v, sl = s["views"], s.get("slam", {})
            f = lambda x, p=4: "-" if x is None else f"{x:.{p}f}"  # noqa: E731
            lines.append(f"| {name} | {f(v['abs_rel'])} | {f(v['baseline_abs_rel'])} | {f(v['abs_rel'] / v['baseline_abs_rel'], 2)} | "
                         f"{f(v['delta1'], 3)} | {f(v['rot_err_deg'], 2)} | {f(v['baseline_rot_err_deg'], 2)} | "
                         f"{f(v['rot_err_deg'] / v['baseline_rot_err_deg'], 2)} | {f(v['trans_dir_err_deg'], 1)} | "
                         f"{f(sl.get('ate_rmse_m'))} | {f(sl.get('static_ate_rmse_m'))} | {f(sl.get('ate_ratio'), 2)} |")
        lines.append("")
    if res.get("finetune_vs_lora"):
        lines += ["## Full fine-tuning vs LoRA (the same data and steps, from the same checkpoint)", "",
                  "| fine-tune | trainable parameters | lr | time (s) | peak memory (MB) | domain AbsRel | domain rot (deg) | "
                  "heldout AbsRel | heldout rot (deg) |", "|---|" + "---|" * 8]
        for name, c in res["finetune_vs_lora"].items():
            lines.append(f"| {name} | {c['trainable_parameters']:,} of {c['parameters']:,} | {c['lr']:g} | {c['time_s']:.0f} | "
                         f"{c['peak_memory_mb']:.0f} | {c['domain_abs_rel']:.4f} | {c['domain_rot_err_deg']:.2f} | "
                         f"{c['heldout_abs_rel']:.4f} | {c['heldout_rot_err_deg']:.2f} |")
        lines += ["", "Peak memory is the process's resident peak on this CPU machine (the metrics' "
                  "`peak_memory_mb`, max over the run); times are each stage's wall clock in this run, so on a "
                  "machine shared with other work they carry its load (`load_average` in the JSON: the 1-minute "
                  "load when each stage ended).", ""]
    lines += ["## Targets (issue 21)", ""]
    for k, v in res["targets"].items():
        lines.append(f"- {k}: {v}")
    lines += ["", f"Times: {', '.join(f'{k} {v:.0f} s' for k, v in res['times_s'].items())}.", "",
              f"Curves: `{res['config'].get('results', 'learning')}_curves.png`."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="benchmarks/learning.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", help="key=value overrides of LearningConfig (out=DIR ...)")
    add_logging_args(parser)
    args = parser.parse_args(argv)
    setup_logging(args.quiet, args.verbose)
    cfg = load_config(LearningConfig, None, args.overrides)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    times = {}
    t0 = time.perf_counter()
    paths = make_data(cfg, out / "data")
    times["data"] = time.perf_counter() - t0
    pretrained = Path(cfg.pretrained) if cfg.pretrained else out / "pretrain" / "model.safetensors"
    if not cfg.pretrained:
        t0 = time.perf_counter()
        pretrain(cfg, paths, out / "pretrain")
        times["pretrain"] = time.perf_counter() - t0
    elif not pretrained.is_file():
        raise SystemExit(f"learning: pretrained={pretrained}: no such checkpoint")
    t0 = time.perf_counter()
    finetune(cfg, paths, pretrained, out / "finetune")
    times["finetune"] = time.perf_counter() - t0
    loads = {"finetune": os.getloadavg()[0]}
    t0 = time.perf_counter()
    finetune(cfg, paths, pretrained, out / "finetune_lora", lora=True)
    times["finetune_lora"] = time.perf_counter() - t0
    loads["finetune_lora"] = os.getloadavg()[0]
    t0 = time.perf_counter()
    scores = {}
    for name, ckpt in (("random", None), ("pretrain", pretrained),
                       ("finetune", out / "finetune" / "model.safetensors"),
                       ("finetune_lora", out / "finetune_lora" / "model.safetensors")):
        scores[name] = {}
        for where in ("heldout", "domain_val"):
            s = {"views": score_views(ckpt, paths[where], cfg)}
            if ckpt is not None:
                s["slam"] = score_slam(ckpt, paths[where], cfg, out / "eval" / name / where)
            scores[name][where] = s
            log.info("%s on %s: %s", name, where, s)
    times["scoring"] = time.perf_counter() - t0
    pre, ft = scores["pretrain"], scores["finetune"]
    h, hv = pre["heldout"], pre["heldout"]["views"]
    targets = {
        "pretrain heldout AbsRel <= 0.6 x constant": hv["abs_rel"] <= TARGETS["abs_rel"] * hv["baseline_abs_rel"],
        "pretrain heldout rotation <= 0.6 x identity": hv["rot_err_deg"] <= TARGETS["rot_err_deg"] * hv["baseline_rot_err_deg"],
        "pretrain heldout SLAM ATE <= 0.5 x static": (h["slam"]["ate_ratio"] or 9.9) <= TARGETS["ate_rmse_m"],
    }
    def improvement(a, b):  # relative error reduction from a to b
        return 1.0 - b / a
    dv_pre, dv_ft = pre["domain_val"]["views"], ft["domain_val"]["views"]
    hv_ft = ft["heldout"]["views"]
    gains = {"domain AbsRel": improvement(dv_pre["abs_rel"], dv_ft["abs_rel"]),
             "domain rotation": improvement(dv_pre["rot_err_deg"], dv_ft["rot_err_deg"]),
             "heldout AbsRel change": hv_ft["abs_rel"] / hv["abs_rel"] - 1.0,
             "heldout rotation change": hv_ft["rot_err_deg"] / hv["rot_err_deg"] - 1.0}
    targets["finetune: domain metrics improve >= 25 %"] = min(gains["domain AbsRel"], gains["domain rotation"]) >= 0.25
    targets["finetune: heldout metrics degrade <= 10 %"] = max(gains["heldout AbsRel change"], gains["heldout rotation change"]) <= 0.10
    runs = {"pretrain": pretrained.parent, "finetune": out / "finetune", "finetune_lora": out / "finetune_lora"}
    curves_png({k: v for k, v in runs.items() if (v / "metrics.jsonl").is_file()}, RESULTS / f"{cfg.results}_curves.png")
    from training.curves import read_metrics

    comparison = {}
    for name, lr in (("finetune", cfg.finetune_lr), ("finetune_lora", cfg.lora_lr)):
        summary = json.loads((out / name / "summary.json").read_text())
        records = read_metrics(out / name / "metrics.jsonl")
        sc = scores[name]
        comparison[name] = {"parameters": summary["parameters"], "trainable_parameters": summary["trainable_parameters"],
                            "lr": lr, "time_s": times[name], "load_average": loads[name],
                            "peak_memory_mb": max(r.get("peak_memory_mb", 0.0) for r in records),
                            "domain_abs_rel": sc["domain_val"]["views"]["abs_rel"],
                            "domain_rot_err_deg": sc["domain_val"]["views"]["rot_err_deg"],
                            "heldout_abs_rel": sc["heldout"]["views"]["abs_rel"],
                            "heldout_rot_err_deg": sc["heldout"]["views"]["rot_err_deg"]}
    res = {"config": asdict(cfg), "machine": f"{platform.machine()}, {os.cpu_count()} CPUs", "times_s": times,
           "scores": scores, "finetune_changes": gains, "finetune_vs_lora": comparison, "targets": targets}
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_json(RESULTS / f"{cfg.results}.json", res)
    atomic_write_text(RESULTS / f"{cfg.results}.md", markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
