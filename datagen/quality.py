"""How good generated sequences are as SLAM training data: the distributions issue 14's targets
are about, computed from a dataset folder alone (the shards and the manifest). Torch-free.

Per keyframe: median valid depth, the share of pixels nearer than NEAR_M, the grey-level std
(a blank wall has almost none). Per pair of consecutive stored keyframes while walking (neither
is part of an in-place look-around sweep): the relative rotation angle, the step length, and
whether the step goes backwards (against the planned motion between the two planned poses).
Per sequence: the number of regions visited. `summarize_quality` reduces them to the numbers
the targets name; `plot_quality` draws their histograms.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .shards import SHARD_DIR, decode_sample, iter_shard, read_manifest, split_key

NEAR_M = 0.5  # "too close": median depth under this, or a quarter of the pixels under it
NEAR_SHARE = 0.25
BLANK_GREY_STD = 10.0


def grey_std(rgb: np.ndarray) -> float:
    """Std of the grey level (ITU-R BT.601 luma, 0-255) of an RGB uint8 image."""
    rgb = np.asarray(rgb, np.float32)
    return float((rgb @ np.array([0.299, 0.587, 0.114], np.float32)).std())


def frame_depth_stats(depth_m: np.ndarray, near_m: float = NEAR_M) -> tuple[float, float, float]:
    """(median of the valid depths (nan when none), share of all pixels with a valid depth
    under near_m, share of valid pixels). Depth 0 (or non-finite) is invalid."""
    d = np.asarray(depth_m, np.float64)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return float("nan"), 0.0, 0.0
    return float(np.median(d[valid])), float(np.mean(valid & (d < near_m))), float(valid.mean())


def pair_motion(cam2world: np.ndarray, planned_cam2world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For consecutive poses (N, 4, 4): rotation angle (deg), step length (m), and whether the
    step goes backwards: its component along the planned step is negative (N - 1 each)."""
    T = np.asarray(cam2world, np.float64)
    P = np.asarray(planned_cam2world, np.float64)
    R_rel = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
    cos = np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    step = T[1:, :3, 3] - T[:-1, :3, 3]
    planned_step = P[1:, :3, 3] - P[:-1, :3, 3]
    backwards = (step * planned_step).sum(axis=1) < 0
    return np.degrees(np.arccos(cos)), np.linalg.norm(step, axis=1), backwards


@dataclass
class SequenceQuality:
    id: str
    category: str | None
    regions: int
    median_depth_m: np.ndarray  # per keyframe
    near_share: np.ndarray
    grey_std: np.ndarray
    walk_rotation_deg: np.ndarray  # per consecutive walking pair
    walk_step_m: np.ndarray
    walk_backwards: np.ndarray
    extra: dict = field(default_factory=dict)  # what the manifest records about rejections


def sequence_quality(dataset: Path, seq: dict, max_image_frames: int = 0) -> SequenceQuality:
    """The numbers of one sequence. Poses come from every frame; images are decoded for all of
    them, or for `max_image_frames` evenly spaced ones (> 0) where a summary need not read a
    whole long dataset."""
    n = int(seq["num_frames"])
    picked = None if max_image_frames <= 0 else \
        set(np.linspace(0, max(n - 1, 0), min(max_image_frames, n)).round().astype(int).tolist())
    infos, images = [], []
    for raw in iter_shard(Path(dataset) / SHARD_DIR / seq["shard"]):
        sid, idx = split_key(raw["__key__"])
        if sid != seq["id"]:
            continue
        infos.append((idx, json.loads(raw["json"])))
        if picked is None or idx in picked:
            f = decode_sample(raw)
            images.append((idx, frame_depth_stats(f.depth_m), grey_std(f.rgb)))
    infos.sort(key=lambda f: f[0])
    images.sort(key=lambda f: f[0])
    stats = np.array([st for _, st, _ in images]).reshape(-1, 3)
    greys = np.array([g for _, _, g in images])
    T = np.array([np.asarray(i["cam2world"], float) for _, i in infos]).reshape(-1, 4, 4)
    planned = np.array([np.asarray(i.get("planned_cam2world", i["cam2world"]), float) for _, i in infos]).reshape(-1, 4, 4)
    look = np.array([bool(i.get("look_around", False)) for _, i in infos])
    if len(T) >= 2:
        rot, step, back = pair_motion(T, planned)
        walking = ~look[:-1] & ~look[1:]
        rot, step, back = rot[walking], step[walking], back[walking]
    else:
        rot = step = np.zeros(0)
        back = np.zeros(0, bool)
    extra = {k: seq[k] for k in ("rejections", "dropped_keyframes") if k in seq}
    return SequenceQuality(seq["id"], seq.get("category"), len(seq.get("regions") or []), stats[:, 0], stats[:, 1],
                           greys, rot, step, back, extra)


def dataset_quality(dataset_dir) -> list[SequenceQuality]:
    dataset = Path(dataset_dir)
    return [sequence_quality(dataset, s) for s in read_manifest(dataset)["sequences"]]


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def summarize_quality(seqs: list[SequenceQuality]) -> dict:
    """The target numbers (see issue 14) over all sequences."""
    cat = lambda name: np.concatenate([getattr(s, name) for s in seqs]) if seqs else np.zeros(0)  # noqa: E731
    med, near, grey = cat("median_depth_m"), cat("near_share"), cat("grey_std")
    rot, step, back = cat("walk_rotation_deg"), cat("walk_step_m"), cat("walk_backwards").astype(bool)
    regions = {c: [s.regions for s in seqs if s.category == c] for c in sorted({str(s.category) for s in seqs})}
    rejections: dict = {}
    dropped: dict = {}
    for s in seqs:
        for k, v in (s.extra.get("rejections") or {}).items():
            rejections[k] = rejections.get(k, 0) + int(v)
        d = s.extra.get("dropped_keyframes")
        for k, v in (d.items() if isinstance(d, dict) else [("total", d or 0)]):
            dropped[k] = dropped.get(k, 0) + int(v)
    n = max(len(med), 1)
    return {
        "sequences": len(seqs),
        "keyframes": int(len(med)),
        "median_depth_under_0.5m_share": float(np.mean(np.nan_to_num(med, nan=0.0) < NEAR_M)) if len(med) else 0.0,
        "quarter_pixels_under_0.5m_share": float(np.mean(near >= NEAR_SHARE)) if len(near) else 0.0,
        "blank_frames": int(np.sum(grey < BLANK_GREY_STD)),
        "blank_share": float(np.sum(grey < BLANK_GREY_STD) / n),
        "walk_pairs": int(len(rot)),
        "walk_rotation_deg": {"median": _pct(rot, 50), "p95": _pct(rot, 95), "max": _pct(rot, 100)},
        "walk_step_m": {"min": _pct(step, 0), "p5": _pct(step, 5), "median": _pct(step, 50), "p95": _pct(step, 95),
                        "max": _pct(step, 100)},
        "walk_step_in_0.05_0.2_share": float(np.mean((step >= 0.05) & (step <= 0.2))) if len(step) else 0.0,
        "walk_step_under_5cm_share": float(np.mean(step < 0.05)) if len(step) else 0.0,
        "walk_backwards": int(back.sum()),
        "regions_per_sequence": {c: {"median": float(np.median(v)), "min": int(min(v)), "max": int(max(v))}
                                 for c, v in regions.items() if v},
        "rejections": rejections,
        "dropped_keyframes": dropped,
    }


def format_quality(summary: dict) -> str:
    r, s = summary["walk_rotation_deg"], summary["walk_step_m"]
    lines = [
        f"keyframes with images checked: {summary['keyframes']} in {summary['sequences']} sequences",
        f"median depth < 0.5 m: {100 * summary['median_depth_under_0.5m_share']:.1f} % of keyframes; "
        f">= 25 % of pixels nearer than 0.5 m: {100 * summary['quarter_pixels_under_0.5m_share']:.1f} %; "
        f"blank (grey std < {BLANK_GREY_STD:g}): {summary['blank_frames']}",
        f"walking pairs {summary['walk_pairs']}: rotation median {r['median']:.2f} deg, p95 {r['p95']:.2f}, "
        f"max {r['max']:.2f}; step min {s['min']:.3f} m, median {s['median']:.3f}, max {s['max']:.3f}; "
        f"in [0.05, 0.2] m: {100 * summary['walk_step_in_0.05_0.2_share']:.1f} %, under 5 cm: "
        f"{100 * summary['walk_step_under_5cm_share']:.1f} %, backwards: {summary['walk_backwards']}",
        "regions per sequence: " + ", ".join(f"{c} median {v['median']:g} (min {v['min']}, max {v['max']})"
                                             for c, v in summary["regions_per_sequence"].items()),
    ]
    if summary["rejections"] or summary["dropped_keyframes"]:
        lines.append(f"rejected draws by reason: {json.dumps(summary['rejections'], sort_keys=True)}; "
                     f"dropped keyframes: {json.dumps(summary['dropped_keyframes'], sort_keys=True)}")
    return "\n".join(lines)


def plot_quality(seqs: list[SequenceQuality], out_path) -> None:
    """A PNG of histograms: median depth, near-pixel share, grey std, walking rotation and step,
    regions per sequence."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from slamformer.core.io import atomic_path

    cat = lambda name: np.concatenate([getattr(s, name) for s in seqs]) if seqs else np.zeros(0)  # noqa: E731
    panels = [("median depth (m)", np.nan_to_num(cat("median_depth_m")), NEAR_M),
              ("share of pixels < 0.5 m", cat("near_share"), NEAR_SHARE),
              ("grey-level std", cat("grey_std"), BLANK_GREY_STD),
              ("walking: rotation between keyframes (deg, > 20 at 20)", np.minimum(cat("walk_rotation_deg"), 20.0), 6.0),
              ("walking: step between keyframes (m, > 0.3 at 0.3)", np.minimum(cat("walk_step_m"), 0.3), None),
              ("regions per sequence", np.array([s.regions for s in seqs], float), None)]
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5))
    for ax, (title, values, mark) in zip(axes.ravel(), panels):
        values = values[np.isfinite(values)]
        if len(values):
            ax.hist(values, bins=min(40, max(5, len(np.unique(values)))), color="#4a7ab5")
        if mark is not None:
            ax.axvline(mark, color="#c0392b", lw=1)
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    with atomic_path(Path(out_path)) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)
