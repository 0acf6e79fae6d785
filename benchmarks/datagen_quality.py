"""Measure the generated data against issue 14's targets: before (the old behaviour, selected by
config overrides) and after (the configs as they are), generated in the same run on the same
scenes, for configs/datagen/procedural.yaml and for hm3d.yaml's navigation settings over the
same procedural scenes.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/datagen_quality.py [--width 518 --height 392]

Numbers (datagen.quality): keyframes with median depth < 0.5 m, with a quarter of their pixels
nearer than 0.5 m, blank ones; camera centres within 0.3 m of the scene geometry (measured with
the scene's collision mesh, datagen.clearance); rotation and step between consecutive walking
keyframes; regions per sequence. Results: benchmarks/results/datagen_quality.json and .md (and a
histogram PNG per variant).

Lighting (the scenes' baked light, datagen.scenes.lighting): for every `after` dataset, evenly
spaced stored keyframes (--lighting-frames per sequence) are rendered again from their stored
poses in the lit scene and in an unlit copy of it (generated here with lighting=False), with the
builtin renderer: grey-level mean (brightness) and std (contrast), their lit/unlit ratios, and
the share of frames the blank check (grey std < datagen.quality.BLANK_GREY_STD) would reject;
benchmarks/results/datagen_quality_<variant>_lighting.png shows each sequence's middle one of
them, unlit above lit.
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from datagen.quality import dataset_quality, plot_quality, summarize_quality  # noqa: E402
from datagen.shards import read_manifest  # noqa: E402
from slamformer.core.io import atomic_write_json, atomic_write_text  # noqa: E402

CONFIG = ROOT / "configs" / "datagen" / "procedural.yaml"
# hm3d.yaml's navigation and trajectory settings, applied to the procedural scenes
HM3D_SETTINGS = ["sim.agent_radius=0.1", "start_goal.max_geodesic_m=0.0", "start_goal.candidates=1000",
                 "start_goal.max_tries=400", "start_goal.floor_change_fraction=0.3",
                 "trajectory.look_around_every_m=8.0"]
# the behaviour before issue 14: independent per-keyframe perturbation draws, the shortest path
# as the planner gives it, no image checks, single start/goal pairs
BEFORE = ["perturb.mode=independent", "trajectory.path_shaping=false", "trajectory.max_yaw_deg_per_m=90.0",
          "trajectory.heading_smoothing_m=0.5", "perturb.min_median_depth_m=0.0",
          "perturb.max_near_share=1.0", "perturb.min_grey_std=0.0", "start_goal.min_regions=0"]
NEAR_CLEARANCE_M = 0.3


def _generate(out: Path, cache: Path, overrides: list[str]) -> float:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "datagen", "generate", "--config", str(CONFIG), f"out={out}",
           f"scenes.cache_dir={cache}", *overrides]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return time.perf_counter() - t0


def camera_clearances(dataset: Path) -> np.ndarray:
    """Clearance (m) of every stored keyframe's camera centre from the scene's collision mesh."""
    from slamformer.core.config import load_config

    from datagen.clearance import ClearanceChecker
    from datagen.config import DatagenConfig
    from datagen.shards import SHARD_DIR, iter_shard
    from datagen.sim import open_scene
    from datagen.sources import list_scenes, materialize

    import json

    cfg = load_config(DatagenConfig, dataset / "config.yaml", [f"out={dataset}"])
    entries = {e.key: e for e in list_scenes(cfg)}
    manifest = read_manifest(dataset)
    out = []
    for key, entry in entries.items():
        seqs = [s for s in manifest["sequences"] if s["id"].startswith(key + "_")]
        if not seqs:
            continue
        with open_scene(materialize(entry, cfg), backend="builtin", agent_radius=cfg.sim.agent_radius) as sim:
            checker = ClearanceChecker.for_simulator(sim)
            for s in seqs:
                for raw in iter_shard(dataset / SHARD_DIR / s["shard"]):
                    T = np.asarray(json.loads(raw["json"])["cam2world"], float)
                    out.append(checker(T[:3, 3]))
    return np.asarray(out)


def lighting_brightness(dataset: Path, unlit_dir: Path, frames_per_sequence: int, png: Path | None = None) -> dict:
    """Brightness and contrast of the same stored keyframes rendered in the lit scenes and in
    unlit copies of them (see the module docstring); `png`: the middle keyframe of every
    sequence, unlit above lit, side by side."""
    from slamformer.core.config import load_config

    from datagen.config import DatagenConfig
    from datagen.quality import BLANK_GREY_STD, grey_std
    from datagen.scenes.procedural import generate
    from datagen.shards import SHARD_DIR, iter_shard, split_key
    from datagen.sim import open_scene
    from datagen.sources import list_scenes, materialize

    import json

    cfg = load_config(DatagenConfig, dataset / "config.yaml", [f"out={dataset}"])
    manifest = read_manifest(dataset)
    lum = np.array([0.299, 0.587, 0.114])
    grey = {"lit": [], "unlit": []}
    std = {"lit": [], "unlit": []}
    tiles = []  # (unlit, lit) of each sequence's middle keyframe
    for entry in list_scenes(cfg):
        seqs = [s for s in manifest["sequences"] if s["id"].startswith(entry.key + "_")]
        if not seqs:
            continue
        lit = materialize(entry, cfg)
        unlit = generate(entry.seed, unlit_dir, preset=entry.preset, scene_id=entry.key, lighting=False,
                         **{k: v for k, v in dict(cfg.scenes.params).items() if k != "lighting"})
        with open_scene(lit, backend="builtin") as s_lit, open_scene(unlit, backend="builtin") as s_unlit:
            for s in seqs:
                n = int(s["num_frames"])
                picked = set(np.linspace(0, n - 1, min(frames_per_sequence, n)).round().astype(int).tolist())
                for raw in iter_shard(dataset / SHARD_DIR / s["shard"]):
                    sid, idx = split_key(raw["__key__"])
                    if sid != s["id"] or idx not in picked:
                        continue
                    info = json.loads(raw["json"])
                    K, T = np.asarray(info["K"], float), np.asarray(info["cam2world"], float)
                    pair = {}
                    for name, sim in (("lit", s_lit), ("unlit", s_unlit)):
                        rgb, _ = sim.render(K, cfg.render.width, cfg.render.height, T)
                        grey[name].append(float((rgb.astype(float) @ lum).mean()))
                        std[name].append(grey_std(rgb))
                        pair[name] = rgb
                    if idx == sorted(picked)[len(picked) // 2]:
                        tiles.append(np.concatenate([pair["unlit"], pair["lit"]], 0))
    if png is not None and tiles:
        from PIL import Image

        Image.fromarray(np.concatenate(tiles, 1)).save(png)
    g = {k: np.asarray(v) for k, v in grey.items()}
    sd = {k: np.asarray(v) for k, v in std.items()}
    if not len(g["lit"]):
        raise RuntimeError(f"{dataset}: no keyframes to measure the lighting on")
    return {"frames": int(len(g["lit"])),
            "grey_mean_lit": round(float(g["lit"].mean()), 2), "grey_mean_unlit": round(float(g["unlit"].mean()), 2),
            "grey_median_ratio": round(float(np.median(g["lit"]) / np.median(g["unlit"])), 3),
            "grey_std_lit": round(float(sd["lit"].mean()), 2), "grey_std_unlit": round(float(sd["unlit"].mean()), 2),
            "blank_share_lit": float(np.mean(sd["lit"] < BLANK_GREY_STD)),
            "blank_share_unlit": float(np.mean(sd["unlit"] < BLANK_GREY_STD))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--variants", nargs="+", default=["procedural", "hm3d_settings"])
    ap.add_argument("--only", choices=["before", "after"], help="measure one side only")
    ap.add_argument("--keep", help="keep the generated datasets in this folder")
    ap.add_argument("--set", nargs="*", default=[], help="extra config overrides for both sides (key=value)")
    ap.add_argument("--lighting-frames", type=int, default=12,
                    help="keyframes per sequence rendered lit and unlit (0: skip the lighting numbers)")
    args = ap.parse_args()
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_quality_"))
    results = {}
    try:
        cache = tmp / "scenes"
        for variant in args.variants:
            base = [f"render.width={args.width}", f"render.height={args.height}", *args.set]
            base += HM3D_SETTINGS if variant == "hm3d_settings" else []
            for side in (["before", "after"] if args.only is None else [args.only]):
                overrides = base + (BEFORE if side == "before" else [])
                out = tmp / f"{variant}_{side}"
                if out.exists():
                    shutil.rmtree(out)
                wall = _generate(out, cache, overrides)
                seqs = dataset_quality(out)
                summary = summarize_quality(seqs)
                clear = camera_clearances(out)
                summary["camera_within_0.3m_share"] = float(np.mean(clear < NEAR_CLEARANCE_M)) if len(clear) else 0.0
                summary["generate_wall_s"] = round(wall, 2)
                summary["keyframes_per_s"] = round(summary["keyframes"] / wall, 1)
                summary["overrides"] = overrides
                plot_quality(seqs, ROOT / "benchmarks" / "results" / f"datagen_quality_{variant}_{side}.png")
                if side == "after" and args.lighting_frames > 0:
                    summary["lighting"] = lighting_brightness(
                        out, tmp / f"unlit_{variant}", args.lighting_frames,
                        ROOT / "benchmarks" / "results" / f"datagen_quality_{variant}_lighting.png")
                    lt = summary["lighting"]
                    print(f"{variant:<14} lighting: {lt['frames']} frames, grey mean lit {lt['grey_mean_lit']:.1f} "
                          f"unlit {lt['grey_mean_unlit']:.1f} (median ratio {lt['grey_median_ratio']:.3f}), grey std "
                          f"lit {lt['grey_std_lit']:.1f} unlit {lt['grey_std_unlit']:.1f}, blank lit "
                          f"{100 * lt['blank_share_lit']:.1f} % unlit {100 * lt['blank_share_unlit']:.1f} %", flush=True)
                results[f"{variant}/{side}"] = summary
                print(f"{variant:<14} {side:<6} keyframes {summary['keyframes']:>5}  "
                      f"median<0.5m {100 * summary['median_depth_under_0.5m_share']:5.1f} %  "
                      f"quarter<0.5m {100 * summary['quarter_pixels_under_0.5m_share']:5.1f} %  "
                      f"cam<0.3m {100 * summary['camera_within_0.3m_share']:5.1f} %  "
                      f"rot med {summary['walk_rotation_deg']['median']:.2f} p95 {summary['walk_rotation_deg']['p95']:.2f}  "
                      f"step in [0.05,0.2] {100 * summary['walk_step_in_0.05_0.2_share']:5.1f} %  "
                      f"back {summary['walk_backwards']}  regions {summary['regions_per_sequence']}", flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    out_json = ROOT / "benchmarks" / "results" / "datagen_quality.json"
    record = {"measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "machine": f"{os.cpu_count()} CPUs, {platform.platform()}", "width": args.width,
              "height": args.height, "results": results}
    atomic_write_json(out_json, record)
    atomic_write_text(out_json.with_suffix(".md"), render_markdown(record))
    return 0


def render_markdown(record: dict) -> str:
    lines = ["# datagen quality: the generated data against issue 14's targets", "",
             "Written by `benchmarks/datagen_quality.py`: `before` is the old behaviour (config overrides "
             "`" + " ".join(BEFORE) + "`), `after` the configs as they are, generated in the same run on the same "
             "procedural scenes. `hm3d_settings` = procedural.yaml with hm3d.yaml's navigation settings "
             "(agent radius 0.1, no geodesic upper bound, ...).", "",
             f"{record['machine']}; {record['width']}x{record['height']}; measured {record['measured_at']}.", "",
             "| variant | side | keyframes | median depth < 0.5 m | 1/4 px < 0.5 m | blank | camera < 0.3 m "
             "| rot median (deg) | rot p95 | step in [0.05, 0.2] m | step < 5 cm | backwards | regions/seq (median) "
             "| rejections | dropped | keyframes/s |",
             "|" + "---|" * 16]
    for key, s in record["results"].items():
        variant, side = key.split("/")
        regions = ", ".join(f"{c} {v['median']:g}" for c, v in s["regions_per_sequence"].items())
        lines.append(f"| {variant} | {side} | {s['keyframes']} | {100 * s['median_depth_under_0.5m_share']:.1f} % "
                     f"| {100 * s['quarter_pixels_under_0.5m_share']:.1f} % | {s['blank_frames']} "
                     f"| {100 * s['camera_within_0.3m_share']:.1f} % | {s['walk_rotation_deg']['median']:.2f} "
                     f"| {s['walk_rotation_deg']['p95']:.2f} | {100 * s['walk_step_in_0.05_0.2_share']:.1f} % "
                     f"| {100 * s['walk_step_under_5cm_share']:.1f} % | {s['walk_backwards']} | {regions} "
                     f"| {s['rejections']} | {s['dropped_keyframes']} | {s['keyframes_per_s']} |")
    lit = [(k, s["lighting"]) for k, s in record["results"].items() if "lighting" in s]
    if lit:
        lines += ["", "Lighting: the same stored keyframes rendered in the lit scenes and in unlit copies "
                  "(builtin renderer); grey level = BT.601 luma, 0-255.", "",
                  "| variant | frames | grey mean lit | grey mean unlit | median ratio lit/unlit | grey std lit "
                  "| grey std unlit | blank lit | blank unlit |", "|" + "---|" * 9]
        for key, lt in lit:
            lines.append(f"| {key.split('/')[0]} | {lt['frames']} | {lt['grey_mean_lit']:.1f} | {lt['grey_mean_unlit']:.1f} "
                         f"| {lt['grey_median_ratio']:.3f} | {lt['grey_std_lit']:.1f} | {lt['grey_std_unlit']:.1f} "
                         f"| {100 * lt['blank_share_lit']:.1f} % | {100 * lt['blank_share_unlit']:.1f} % |")
    lines += ["", "Targets: median depth < 0.5 m at most 0.5 %; 1/4 px < 0.5 m at most 3 %; walking rotation "
              "median at most 1.5 deg, p95 at most 6; steps in [0.05, 0.2] m for at least 95 %, none backwards; "
              "median regions per sequence at least 4 for house and multi-floor.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
