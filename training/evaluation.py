"""The SLAM evaluation on a dataset in the shard format, as functions (`evaluate_sequences`,
`evaluate_sequence`, `EvalConfig`): what `python -m training.evaluate` runs (its docstring
describes the outputs and metrics), the trainer's SLAM validation, the demo and
`training.paper_benchmarks` call. The CLI lives in `training.evaluate`.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datagen.shards import SHARD_DIR, ShardFormatError, decode_sample, iter_shard, read_manifest
from slamformer.core.config import ConfigError
from slamformer.core.geometry import depth_to_world_points
from slamformer.core.io import atomic_write_json, atomic_write_text
from slamformer.core.logs import progress
from slamformer.slam.config import SLAMConfig, validate as validate_slam

log = logging.getLogger("training.evaluate")  # the CLI's name: one logger for the evaluation
DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "slam" / "evaluate.yaml"
KEYFRAME_SOURCES = ("detect", "dataset", "all")
EXIT_NO_RESULT, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 1, 2, 130
MEAN_KEYS = ("ate_rmse_m", "ate_all_frames_rmse_m", "static_ate_rmse_m", "ate_ratio", "frontend_ate_rmse_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "accuracy_m",
             "completion_m", "chamfer_m", "completion_ratio", "fps", "frontend_fps", "keyframes", "frames")


@dataclass
class EvalConfig:
    slam: SLAMConfig = field(default_factory=SLAMConfig)
    sequences: list[str] = field(default_factory=list)   # ids to evaluate; empty = all in the manifest
    max_sequences: int = 0                               # 0 = all
    # detect: the runner's keyframe test on every frame (the paper's protocol); dataset: the
    # frames the dataset marks is_keyframe, each one a keyframe; all: every frame a keyframe.
    keyframes: str = "detect"
    frontend_only: bool = True                           # also run without backend (frontend ATE)
    per_frame: bool = False                              # also the ATE of every input frame's pose (second column)
    reconstruction: bool = True
    num_points: int = 200_000                            # sampled from each side (NICER-SLAM)
    gt_points_per_keyframe: int = 20_000                 # GT depth pixels drawn per keyframe before sampling
    icp: bool = True
    icp_threshold_m: float = 0.1
    completion_threshold_m: float = 0.05
    seed: int = 0
    recording: bool = False                              # OUT/<sequence>/recording.rrd (rerun; the viz extra)


def validate(cfg: EvalConfig) -> EvalConfig:
    validate_slam(cfg.slam)
    if cfg.slam.viewer.kind != "none":  # two runs per sequence, many sequences: one file each is ours to name
        raise ConfigError("key 'slam.viewer.kind': training.evaluate does not take the runner's viewer; "
                          "recording=true writes OUT/<sequence>/recording.rrd for each sequence")
    if cfg.keyframes not in KEYFRAME_SOURCES:
        raise ConfigError(f"key 'keyframes': must be one of {KEYFRAME_SOURCES}, got {cfg.keyframes!r}")
    for key in ("num_points", "gt_points_per_keyframe", "max_sequences"):
        if getattr(cfg, key) < 0:
            raise ConfigError(f"key '{key}': must be >= 0, got {getattr(cfg, key)}")
    return cfg


# ---------------------------------------------------------------- data
def sequence_frames(dataset_dir: Path, entry: dict):
    """Decoded frames of one manifest sequence, in stored order."""
    shard = dataset_dir / SHARD_DIR / entry["shard"]
    if not shard.is_file():
        raise ShardFormatError(f"{shard}: shard of sequence '{entry['id']}' is missing")
    prefix = entry["id"] + "/"
    seen = False
    for sample in iter_shard(shard):
        if sample["__key__"].startswith(prefix):
            seen = True
            yield decode_sample(sample)
        elif seen:
            return  # a sequence is stored contiguously
    if not seen:
        raise ShardFormatError(f"{shard}: no frames of sequence '{entry['id']}' (manifest and shard disagree)")


def frame_timestamps(frames_info: list[dict], n: int) -> np.ndarray:
    """The frames' json timestamps when strictly increasing, else the frame indices."""
    ts = np.array([float(f.get("timestamp", math.nan)) for f in frames_info])
    if len(ts) == n and np.isfinite(ts).all() and (np.diff(ts) > 0).all():
        return ts
    log.warning("timestamps missing or not increasing; using frame indices")
    return np.arange(n, dtype=np.float64)


# ---------------------------------------------------------------- one run
def run_slam(model, dataset_dir: Path, entry: dict, cfg: EvalConfig, slam_cfg: SLAMConfig, rng, collect_gt: bool,
             viewer=None):
    """Feed a sequence to a fresh SLAM run (logged to `viewer` if given). Returns (result, gt)
    where gt holds the GT pose, K, timestamp of every taken frame, the image size (w, h) and
    GT points of the keyframes (when collect_gt)."""
    from slamformer.slam import SLAM
    slam = SLAM(model, slam_cfg, viewer=viewer)
    gt_pose, gt_K, gt_info, gt_points, size = {}, {}, {}, [], (0, 0)
    bar = progress(desc=f"{entry['id']}{'' if slam_cfg.backend.enabled else ' (frontend only)'}", total=entry.get("num_frames"),
                   unit="frame")
    for frame in sequence_frames(dataset_dir, entry):
        bar.update(1)
        if cfg.keyframes == "dataset" and not frame.info.get("is_keyframe", True):
            continue
        info = slam.add_frame(frame.rgb, float(frame.frame_index), f"{entry['id']}/{frame.frame_index:06d}")
        if info is None:
            continue
        gt_pose[info.index] = frame.cam2world
        gt_K[info.index] = frame.K
        gt_info[info.index] = frame.info
        size = (frame.rgb.shape[1], frame.rgb.shape[0])
        if info.is_keyframe and collect_gt:
            valid = frame.depth_m > 0
            pts = depth_to_world_points(frame.depth_m, frame.K, frame.cam2world)[valid]
            if cfg.gt_points_per_keyframe and len(pts) > cfg.gt_points_per_keyframe:
                pts = pts[rng.choice(len(pts), cfg.gt_points_per_keyframe, replace=False)]
            gt_points.append(pts)
    bar.close()
    if slam.num_frames == 0:
        raise ShardFormatError(f"sequence '{entry['id']}': no frames to run on")
    result = slam.finish()
    n = slam.num_frames
    stamps = frame_timestamps([gt_info[i] for i in range(n)], n)
    return result, {"pose": np.stack([gt_pose[i] for i in range(n)]), "K": np.stack([gt_K[i] for i in range(n)]),
                    "timestamps": stamps, "size": size,
                    "points": np.concatenate(gt_points) if gt_points else np.zeros((0, 3))}


def _slam_config(cfg: EvalConfig, backend: bool) -> SLAMConfig:
    import copy
    c = copy.deepcopy(cfg.slam)
    if cfg.keyframes in ("dataset", "all"):
        c.keyframe.mode = "all"
    c.backend.enabled = backend and c.backend.enabled
    c.output.per_frame_poses = cfg.per_frame and backend
    return c


def _open_recording(cfg: EvalConfig, entry: dict, out_dir: Path | None):
    """The sequence's recording (OUT/<sequence>/recording.rrd) when `recording=true`, else None."""
    if not cfg.recording:
        return None
    if out_dir is None:
        log.warning("recording=true needs an output folder; no recording of %s is written", entry["id"])
        return None
    from slamformer.slam.config import ViewerConfig
    from slamformer.slam.viewer import SLAMViewer
    vcfg = ViewerConfig(kind="rerun", save=str(out_dir / entry["id"] / "recording.rrd"), live="off")
    return SLAMViewer(vcfg, name=entry["id"], conf_percentile=cfg.slam.output.conf_percentile, evaluation=True)


def evaluate_sequence(model, dataset_dir: Path, entry: dict, cfg: EvalConfig, out_dir: Path | None = None) -> dict:
    """Metrics of one sequence (None where undefined, with the reason in `notes`)."""
    from slamformer import metrics
    from slamformer.slam.outputs import confident_points, write_tum

    rng = np.random.default_rng(cfg.seed)
    viewer = _open_recording(cfg, entry, out_dir)
    try:
        result, gt = run_slam(model, dataset_dir, entry, cfg, _slam_config(cfg, True), rng, cfg.reconstruction, viewer)
    except BaseException:
        if viewer is not None:
            viewer.close()  # what was logged so far stays readable
        raise
    kf = result.frame_indices
    est, ref, stamps = result.cam2world, gt["pose"][kf], gt["timestamps"][kf]
    row = {"frames": result.stats["frames"], "keyframes": int(len(kf)), "backend_passes": result.stats["backend_passes"],
           "fps": result.stats["fps"], "stage_fps": result.stats.get("stage_fps"), "notes": []}
    if out_dir is not None:
        seq_dir = out_dir / entry["id"]
        write_tum(seq_dir / "trajectory.txt", stamps, est)
        write_tum(seq_dir / "groundtruth.txt", stamps, ref)
    sim3 = None
    if len(kf) >= 3:
        try:
            a = metrics.ate(ref, est)
            sim3 = a["sim3"]
            r = metrics.rpe(ref, est)
            static = metrics.static_camera_ate(ref)["rmse"]
            row.update(ate_rmse_m=a["rmse"], ate_mean_m=a["mean"], ate_max_m=a["max"], ate_scale=a["scale"],
                       static_ate_rmse_m=static, ate_ratio=a["rmse"] / static if static > 0 else None,
                       rpe_trans_rmse_m=r["trans"]["rmse"], rpe_rot_rmse_deg=r["rot_deg"]["rmse"])
        except (ValueError, np.linalg.LinAlgError) as e:
            row["notes"].append(f"trajectory metrics undefined: {e}")
        if result.frames is not None and len(result.frames["indices"]) >= 3:  # every input frame's pose
            try:
                idx = result.frames["indices"]
                row["ate_all_frames_rmse_m"] = metrics.ate(gt["pose"][idx], result.frames["cam2world"])["rmse"]
                if out_dir is not None:
                    write_tum(out_dir / entry["id"] / "trajectory_all_frames.txt", gt["timestamps"][idx],
                              result.frames["cam2world"])
            except (ValueError, np.linalg.LinAlgError) as e:
                row["notes"].append(f"per-frame ATE undefined: {e}")
    else:
        row["notes"].append(f"failed: only {len(kf)} keyframe(s) of {row['frames']} frames, ATE needs >= 3 (the model "
                            "saw no motion above slam.keyframe.tau: lower it, or keyframes=dataset / all)")
    if cfg.reconstruction:
        if sim3 is None:
            row["notes"].append("reconstruction not scored: no trajectory alignment")
        else:
            pred, _ = confident_points(result.points, result.conf, result.colors, cfg.slam.output.conf_percentile)
            if len(pred) and len(gt["points"]):
                rec = metrics.reconstruction(pred, gt["points"], sim3, cfg.icp_threshold_m, cfg.num_points,
                                             cfg.completion_threshold_m, cfg.seed, cfg.icp)
                row.update(accuracy_m=rec["accuracy"], completion_m=rec["completion"], chamfer_m=rec["chamfer"],
                           completion_ratio=rec["completion_ratio"])
            else:
                row["notes"].append("reconstruction not scored: no valid points")
    if cfg.frontend_only:
        fe, fe_gt = run_slam(model, dataset_dir, entry, cfg, _slam_config(cfg, False), rng, False)
        row["frontend_fps"] = fe.stats["fps"]
        fkf = fe.frame_indices
        if out_dir is not None:
            write_tum(out_dir / entry["id"] / "trajectory_frontend.txt", fe_gt["timestamps"][fkf], fe.cam2world)
        if len(fkf) >= 3:
            try:
                row["frontend_ate_rmse_m"] = metrics.ate(fe_gt["pose"][fkf], fe.cam2world)["rmse"]
            except (ValueError, np.linalg.LinAlgError) as e:
                row["notes"].append(f"frontend ATE undefined: {e}")
    if viewer is not None:
        aligned = metrics.apply_sim3_to_poses(sim3, est) if sim3 is not None else None
        viewer.evaluation(ref, aligned, gt["K"][kf], gt["size"], gt["points"])
        viewer.close()
    if out_dir is not None:
        atomic_write_json(out_dir / entry["id"] / "metrics.json", row)
        if sim3 is not None:
            write_trajectory_plot(out_dir / entry["id"] / "trajectory.png", ref, metrics.apply_sim3_to_poses(sim3, est),
                                  gt["points"], f"{entry['id']}: ATE {row['ate_rmse_m']:.4f} m, {len(kf)} keyframes")
    return row


def write_trajectory_plot(path: Path, gt_cam2world: np.ndarray, aligned_cam2world: np.ndarray, gt_points: np.ndarray,
                          title: str) -> None:
    """Top-down view (x-z, world Y-up) of the GT and the Sim(3)-aligned estimate over the GT points."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from slamformer.slam.outputs import plot_top_down, save_figure
    fig, ax = plt.subplots(figsize=(7, 6))
    plot_top_down(ax, gt_points, None, {"ground truth": (gt_cam2world[:, :3, 3], "k.-"),
                                        "estimate (Sim(3)-aligned)": (aligned_cam2world[:, :3, 3], "r.-")})
    ax.set_title(title)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def mean_row(rows: dict) -> dict:
    out = {}
    for key in MEAN_KEYS:
        vals = [r[key] for r in rows.values() if r.get(key) is not None and np.isfinite(r[key])]
        out[key] = float(np.mean(vals)) if vals else None
    out["sequences_scored"] = sum(1 for r in rows.values() if r.get("ate_rmse_m") is not None)
    out["sequences"] = len(rows)
    return out


def evaluate_sequences(model, dataset_dir, sequence_ids=None, cfg: EvalConfig | None = None, out_dir=None) -> dict:
    """{"sequences": {id: metrics}, "mean": {...}} for the given (default: all) sequences of a
    shard dataset; with `out_dir` also the per-sequence TUM files and results.json/.md.
    Runs on the model's device and leaves the model's mode and device as they are (pass the
    unwrapped model, e.g. `accelerator.unwrap_model(model)`)."""
    cfg = validate(cfg or EvalConfig())
    dataset_dir = Path(dataset_dir)
    manifest = read_manifest(dataset_dir)
    entries = {s["id"]: s for s in manifest["sequences"]}
    ids = list(sequence_ids or cfg.sequences or entries)
    unknown = [i for i in ids if i not in entries]
    if unknown:
        raise ShardFormatError(f"{dataset_dir}: no sequence(s) {unknown} in the manifest")
    if cfg.max_sequences:
        ids = ids[: cfg.max_sequences]
    out_dir = Path(out_dir) if out_dir is not None else None
    rows = {}
    for sid in progress(ids, desc="sequences"):
        rows[sid] = evaluate_sequence(model, dataset_dir, entries[sid], cfg, out_dir)
        log.info("%s: %s", sid, ", ".join(f"{k} {v:.4g}" for k, v in rows[sid].items() if isinstance(v, float)))
    results = {"sequences": rows, "mean": mean_row(rows)}
    if out_dir is not None:
        atomic_write_json(out_dir / "results.json", results)
        atomic_write_text(out_dir / "results.md", results_markdown(results, dataset_dir))
    return results


def results_markdown(results: dict, dataset_dir) -> str:
    cols = [("keyframes", "kf", "{:.0f}"), ("ate_rmse_m", "ATE (m)", "{:.4f}"),
            ("static_ate_rmse_m", "static camera ATE (m)", "{:.4f}"), ("ate_ratio", "ATE / static", "{:.3f}"),
            ("frontend_ate_rmse_m", "frontend ATE (m)", "{:.4f}"),
            ("rpe_trans_rmse_m", "RPE t (m)", "{:.4f}"), ("rpe_rot_rmse_deg", "RPE r (deg)", "{:.3f}"),
            ("accuracy_m", "Acc (m)", "{:.4f}"), ("completion_m", "Comp (m)", "{:.4f}"), ("chamfer_m", "Chamfer (m)", "{:.4f}"),
            ("fps", "FPS", "{:.2f}")]
    fmt = lambda r, k, f: f.format(r[k]) if r.get(k) is not None else "-"  # noqa: E731
    lines = [f"# SLAM evaluation on `{dataset_dir}`", "",
             "ATE: Sim(3) Umeyama with scale on keyframes (as `evo_ape tum GT EST -as`); static camera: the ATE of a "
             "camera that never moves under the same alignment (the floor; ATE / static < 1 beats it); RPE: consecutive keyframes; "
             "Acc/Comp/Chamfer: NICER-SLAM recipe (trajectory Sim(3), point-to-point ICP, sampled points, NN distances).", "",
             "| sequence | " + " | ".join(c[1] for c in cols) + " |", "|---|" + "---|" * len(cols)]
    for sid, r in results["sequences"].items():
        lines.append(f"| {sid} | " + " | ".join(fmt(r, k, f) for k, _, f in cols) + " |")
    lines.append("| **mean** | " + " | ".join(fmt(results["mean"], k, f) for k, _, f in cols) + " |")
    notes = [f"- {sid}: {n}" for sid, r in results["sequences"].items() for n in r.get("notes", [])]
    return "\n".join(lines + ([""] + notes if notes else [])) + "\n"
