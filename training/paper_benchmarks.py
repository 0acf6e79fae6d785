"""The paper's evaluation on the published benchmarks, from the raw downloads, in one command.

    python -m training.evaluate --benchmark {tum,7scenes,replica} --root DIR --checkpoint CKPT --out OUT
        [--runs K] [sequences=[...]] [key=value ...]

1. `--root` is read in the layout as downloaded and converted once into `OUT/data` (the
   `training.data.convert` layouts `tum`, `sevenscenes`, `replica`; a rerun reuses it);
2. each sequence of the paper's table (or `sequences=[...]`, names as in the table: `360`,
   `chess`, `room0`, ...) is run through `training.evaluate` with the published protocol as the
   defaults: the runner's own keyframe test, the full KV cache (no pruning), 518 px wide, ATE
   after Sim(3) alignment with scale on the keyframes (`evo_ape tum GT EST -as`), plus the ATE
   of every input frame's pose as a second column, Acc / Comp / Chamfer where the paper reports
   them (NICER-SLAM recipe; Replica in centimetres), FPS overall and per stage (input frames
   over each stage's time: keyframe test, frontend, backend, heads);
3. `--runs K` repeats the whole evaluation (runs differ on GPUs) and reports mean and standard
   deviation; `OUT/results.md` / `results.json` hold the paper's layout: one row per sequence
   and the mean, ours beside the paper's figure and the ratio. Each run's own files (TUM
   trajectories, `results.json`) are in `OUT/run-K/`.

The published figures are those of the paper (`../shared/reference/000_686ad8ae160a48d4.txt`):
Table 1 (`tab:tum_ate`), Table 2 (`tab:7scenes_ate`), Table 3 (`tab:replica_ate`), Table 4
(`tab:7scenes_recon`, mean only) and Table 5 (`tab:replica_rec`).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slamformer.core.config import ConfigError
from slamformer.core.io import atomic_write_json, atomic_write_text

log = logging.getLogger("training.evaluate")


@dataclass(frozen=True)
class Benchmark:
    name: str
    converter: str                  # training.data.convert layout
    table: str                      # where the paper's ATE figures are
    sequences: dict                 # table name -> our converted sequence id
    ate: dict                       # table name -> published ATE (m); "mean" too
    recon_table: str = ""
    recon: dict = field(default_factory=dict)   # table name or "mean" -> (acc, comp[, chamfer]) in recon_unit
    recon_unit: str = "m"


_TUM = ("360", "desk", "desk2", "floor", "plant", "room", "rpy", "teddy", "xyz")
_7SCENES = {"chess": "chess", "fire": "fire", "heads": "heads", "office": "office", "pumpkin": "pumpkin",
            "kitchen": "redkitchen", "stairs": "stairs"}
_REPLICA = ("room0", "room1", "room2", "office0", "office1", "office2", "office3", "office4")

BENCHMARKS = {
    "tum": Benchmark(
        "tum", "tum", "Table 1 (tab:tum_ate), TUM RGB-D fr1, uncalibrated",
        {s: f"tum-rgbd_dataset_freiburg1_{s}" for s in _TUM},
        dict(zip(_TUM, (0.067, 0.018, 0.026, 0.079, 0.021, 0.082, 0.017, 0.030, 0.011)), mean=0.039)),
    "7scenes": Benchmark(
        "7scenes", "sevenscenes", "Table 2 (tab:7scenes_ate), 7-Scenes seq-01, uncalibrated",
        {s: f"7scenes-{folder}-seq-01" for s, folder in _7SCENES.items()},
        dict(zip(_7SCENES, (0.039, 0.033, 0.018, 0.070, 0.065, 0.035, 0.033)), mean=0.042),
        "Table 4 (tab:7scenes_recon): mean only", {"mean": (0.017, 0.037, 0.027)}, "m"),
    "replica": Benchmark(
        "replica", "replica", "Table 3 (tab:replica_ate), Replica (NICE-SLAM release), uncalibrated",
        {s: f"replica-{s}" for s in _REPLICA},
        dict(zip(_REPLICA, (0.030, 0.026, 0.027, 0.028, 0.029, 0.038, 0.028, 0.031)), mean=0.030),
        "Table 5 (tab:replica_rec), Acc / Comp in cm",
        {**dict(zip(_REPLICA, ((2.40, 1.86), (1.79, 1.35), (1.83, 1.39), (1.84, 1.37), (1.70, 1.28), (2.44, 1.67),
                               (2.36, 1.89), (2.38, 1.70)))), "mean": (2.09, 1.56)}, "cm"),
}


def protocol_defaults(cfg, bench: Benchmark) -> None:
    """The published protocol on an `EvalConfig` (before the user's overrides are applied)."""
    cfg.keyframes = "detect"
    cfg.slam.pruning.schedule = "none"       # the full KV cache (the author, issue #15)
    cfg.slam.image_width = 518
    cfg.per_frame = True
    cfg.reconstruction = bool(bench.recon)   # TUM: the paper reports no reconstruction
    cfg.frontend_only = bench.name == "tum"  # Table 6: the frontend-only ablation is on TUM


def convert_options(bench: Benchmark, wanted: list[str]) -> dict:
    """Layout options that keep the conversion to what is evaluated: 7-Scenes holds 46
    sequences (~40k frames), the paper's table one per scene (seq-01, ~7k)."""
    if bench.name != "7scenes":
        return {}
    folders = {"seq-01"} if not wanted or any(n in bench.sequences for n in wanted) else set()
    folders |= {n.rsplit("-", 2)[-2] + "-" + n.rsplit("-", 1)[-1] for n in wanted if n.startswith("7scenes-")}
    return {"sequences": ",".join(sorted(folders))}


def convert_raw(bench: Benchmark, root: Path, data: Path, wanted: list[str] | None = None) -> dict:
    """The raw download at `root` in our shard format at `data` (resumable: a rerun keeps it)."""
    from training.data.convert import ConvertError, convert_dataset

    if not root.is_dir():
        raise ConfigError(f"--root {root}: not a folder (the {bench.name} download, as unpacked)")
    try:
        return convert_dataset(bench.converter, root, data, **convert_options(bench, wanted or []))
    except ConvertError as exc:
        raise ConfigError(f"--root {root}: not a {bench.name} layout ({exc})") from None


def select(bench: Benchmark, manifest: dict, wanted: list[str]) -> tuple[dict, list[str]]:
    """{table name: sequence id} of the wanted (default: the paper's) sequences present in the
    converted data, and the names missing from it."""
    present = {s["id"] for s in manifest["sequences"]}
    names = list(wanted) if wanted else list(bench.sequences)
    unknown = [n for n in names if n not in bench.sequences and n not in present]
    if unknown:
        raise ConfigError(f"key 'sequences': {unknown} are not {bench.name} sequences; the paper's: "
                          f"{', '.join(bench.sequences)} (or a converted id)")
    chosen, missing = {}, []
    for n in names:
        sid = bench.sequences.get(n, n)
        (chosen.__setitem__(n, sid) if sid in present else missing.append(n))
    return chosen, missing


def _stats(values: list) -> tuple[float | None, float | None]:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return None, None
    return float(np.mean(vals)), float(np.std(vals)) if len(vals) > 1 else 0.0


def aggregate(bench: Benchmark, chosen: dict, missing: list[str], runs: list[dict]) -> dict:
    """Per table name (and the mean): ours (mean, std over runs) beside the paper's figures."""
    scale = 100.0 if bench.recon_unit == "cm" else 1.0
    keys = {"ate_rmse_m": 1.0, "ate_all_frames_rmse_m": 1.0, "frontend_ate_rmse_m": 1.0, "accuracy_m": scale,
            "completion_m": scale, "chamfer_m": scale, "fps": 1.0, "keyframes": 1.0, "frames": 1.0}
    rows = {}
    for name, sid in chosen.items():
        row = {"sequence_id": sid, "paper_ate_m": bench.ate.get(name)}
        for key, factor in keys.items():
            mean, std = _stats([r["sequences"][sid].get(key) for r in runs])
            row[key] = None if mean is None else mean * factor
            row[key + "_std"] = None if std is None else std * factor
        row["ate_ratio_to_paper"] = (row["ate_rmse_m"] / row["paper_ate_m"]
                                     if row["ate_rmse_m"] is not None and row["paper_ate_m"] else None)
        stages = sorted({k for r in runs for k in (r["sequences"][sid].get("stage_fps") or {})})
        row["stage_fps"] = {k: _stats([(r["sequences"][sid].get("stage_fps") or {}).get(k) for r in runs])[0]
                            for k in stages}
        paper_rec = bench.recon.get(name)
        row["paper_recon"] = list(paper_rec) if paper_rec else None
        row["notes"] = sorted({n for r in runs for n in r["sequences"][sid].get("notes", [])})
        rows[name] = row
    mean = {"paper_ate_m": bench.ate["mean"], "paper_recon": list(bench.recon["mean"]) if "mean" in bench.recon else None}
    for key in keys:
        vals = [row[key] for row in rows.values() if row[key] is not None]
        mean[key] = float(np.mean(vals)) if vals else None
    scored = [row for row in rows.values() if row["ate_rmse_m"] is not None]
    mean["sequences_scored"], mean["sequences"] = len(scored), len(rows)
    # The paper's mean is over its full list: the ratio is only meaningful over the same sequences.
    full = not missing and len(scored) == len(bench.sequences)
    mean["ate_ratio_to_paper"] = mean["ate_rmse_m"] / bench.ate["mean"] if full and mean["ate_rmse_m"] else None
    return {"benchmark": bench.name, "table": bench.table, "recon_table": bench.recon_table,
            "recon_unit": bench.recon_unit, "runs": len(runs), "sequences": rows, "missing": missing, "mean": mean}


def results_markdown(res: dict) -> str:
    unit = res["recon_unit"]

    def num(v, f="{:.3f}"):
        return "-" if v is None else f.format(v)

    def pm(row, key, f="{:.3f}"):
        if row.get(key) is None:
            return "-"
        std = row.get(key + "_std")
        return num(row[key], f) + (f" +- {num(std, f)}" if res["runs"] > 1 and std is not None else "")

    recon = bool(res["recon_table"])
    head = ["sequence", "ATE (m)", "paper ATE", "ours / paper", "ATE all frames (m)"]
    if res["benchmark"] == "tum":
        head.append("frontend-only ATE")
    if recon:
        head += [f"Acc ({unit})", f"Comp ({unit})", f"Chamfer ({unit})", "paper Acc / Comp" + (" / Chamfer" if unit == "m" else "")]
    head += ["kf / frames", "FPS", "FPS per stage"]
    lines = [f"# {res['benchmark']}: SLAM-Former evaluation beside the paper", "",
             f"ATE: {res['table']}; keyframes by the runner's own test, full KV cache, Sim(3) alignment with "
             f"scale (`evo_ape tum GT EST -as`); 'all frames': every input frame's pose, same alignment."
             + (f" Reconstruction: {res['recon_table']} (NICER-SLAM recipe)." if recon else "")
             + f" {res['runs']} run(s)" + (": mean +- standard deviation." if res["runs"] > 1 else "."), "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = list(res["sequences"].items()) + [("**mean**", res["mean"])]
    for name, r in rows:
        cells = [name, pm(r, "ate_rmse_m"), num(r.get("paper_ate_m")), num(r.get("ate_ratio_to_paper"), "{:.2f}"),
                 pm(r, "ate_all_frames_rmse_m")]
        if res["benchmark"] == "tum":
            cells.append(pm(r, "frontend_ate_rmse_m"))
        if recon:
            f = "{:.2f}" if unit == "cm" else "{:.3f}"
            paper = r.get("paper_recon")
            cells += [pm(r, "accuracy_m", f), pm(r, "completion_m", f), pm(r, "chamfer_m", f),
                      " / ".join(f.format(v) for v in paper) if paper else "-"]
        kf = f"{num(r.get('keyframes'), '{:.0f}')} / {num(r.get('frames'), '{:.0f}')}"
        stages = r.get("stage_fps") or {}
        cells += [kf, pm(r, "fps", "{:.1f}"),
                  ", ".join(f"{k} {v:.1f}" for k, v in stages.items() if v is not None) or "-"]
        lines.append("| " + " | ".join(cells) + " |")
    if res["missing"]:
        lines += ["", f"Not in `--root` (not scored): {', '.join(res['missing'])}; the mean's ratio to the paper's "
                      "is given only over the paper's full list."]
    notes = [f"- {name}: {n}" for name, r in res["sequences"].items() for n in r.get("notes", [])]
    return "\n".join(lines + ([""] + notes if notes else [])) + "\n"


def run_benchmark(name: str, root, checkpoint, out, overrides: list[str], runs: int = 1) -> dict:
    """Convert, evaluate `runs` times, aggregate and write OUT/results.{json,md}; returns the results."""
    from slamformer.core.config import load_config, save_config
    from slamformer.slam.__main__ import load_model
    from training.evaluation import DEFAULT_CONFIG, EvalConfig, evaluate_sequences, validate

    if name not in BENCHMARKS:
        raise ConfigError(f"--benchmark {name!r}: one of {', '.join(BENCHMARKS)}")
    if runs < 1:
        raise ConfigError(f"--runs {runs}: must be >= 1")
    bench = BENCHMARKS[name]
    out, root = Path(out), Path(root)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    cfg = load_config(EvalConfig, DEFAULT_CONFIG, [])
    protocol_defaults(cfg, bench)
    # The protocol between the defaults file and the user's key=value: written as the run's
    # base config (OUT/protocol.yaml), the overrides applied on it by the same loader.
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "protocol.yaml")
    cfg = load_config(EvalConfig, out / "protocol.yaml", list(overrides))
    cfg = validate(cfg)
    manifest = convert_raw(bench, root, out / "data", cfg.sequences)
    chosen, missing = select(bench, manifest, cfg.sequences)
    if missing:
        log.warning("%s: not in %s, not scored: %s", name, root, ", ".join(missing))
    if not chosen:
        raise ConfigError(f"--root {root}: none of the {name} sequences asked for is there ({', '.join(missing)})")
    model = load_model(checkpoint, cfg.slam.model_size, cfg.slam.device)
    results = []
    for k in range(runs):
        log.info("%s: run %d of %d over %d sequence(s)", name, k + 1, runs, len(chosen))
        results.append(evaluate_sequences(model, out / "data", list(chosen.values()), cfg, out / f"run-{k}"))
    res = aggregate(bench, chosen, missing, results)
    atomic_write_json(out / "results.json", res)
    atomic_write_text(out / "results.md", results_markdown(res))
    return res
