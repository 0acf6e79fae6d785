"""`python -m datagen inspect DATASET`: a summary of the manifest and pictures to look at.

Writes into DATASET/inspect/ (or --out DIR, for a dataset on read-only storage: the dataset
itself is only read; a folder that cannot be written is refused up front, in one line):
  summary.txt               sequences, frames, lengths, floors, regions, categories, skips
  map_<scene_id>.png        top-down map per scene (one panel per floor): the scene as seen by
                            the keyframes (their depth unprojected to world points, grey by
                            height), each trajectory's planned dense path, its perturbed
                            keyframes with headings, start and goal
  contact_<sequence>.png    RGB and depth of evenly spaced keyframes
  quality.txt, quality.png  median depth, near-pixel share, grey-level std, rotation and step
                            between consecutive walking keyframes, regions per sequence
                            (datagen.quality): numbers and histograms
Needs only the dataset folder (not the scene files). Must not import torch.
`--viewer` / `--save PATH.rrd` show the dataset in rerun instead (datagen.viewer).
"""
from __future__ import annotations

import json
import logging
import re
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from slamformer.core.geometry import depth_to_world_points
from slamformer.core.io import atomic_write_text
from slamformer.core.logs import progress

from . import manifest as manifest_mod
from .shards import SHARD_DIR, decode_sample, iter_shard, read_manifest, split_key

log = logging.getLogger(__name__)

CONTACT_FRAMES = 8
MAP_FRAMES = 80  # frames per sequence whose depth is drawn into the map
MAP_POINTS_PER_FRAME = 1500
QUALITY_IMAGE_FRAMES = 200  # frames per sequence whose depth and image enter quality.txt (poses: all)


def _scene_of(seq: dict) -> str:
    """The scene a sequence shows (its own id where the producer recorded none)."""
    return str(seq["scene_id"] or seq["id"])


def _file_stem(name: str) -> str:
    """A file name part from a scene id (converted ids may hold '/', e.g. HyperSim's scene/camera)."""
    return re.sub(r"[^A-Za-z0-9_.\-]+", "-", name).strip("-") or "x"


def summarize(manifest: dict) -> str:
    seqs = manifest["sequences"]
    lines = [f"format_version {manifest.get('format_version')}, generator {manifest.get('generator')}, "
             f"config hash {manifest.get('config_hash')}, seed {manifest.get('seed')}",
             f"source: {manifest.get('source')}",
             f"sequences: {len(seqs)}, frames: {manifest['totals']['frames']}, shards: {manifest['totals']['shards']}"
             + ("" if manifest.get("complete", True) else "  (INCOMPLETE: rerun generate)")]
    if seqs:
        nf = np.array([s["num_frames"] for s in seqs])
        pl = np.array([s.get("path_length_m", np.nan) for s in seqs], float)
        gd = np.array([s.get("start_goal_geodesic_m", np.nan) for s in seqs], float)
        nr = np.array([len(s.get("regions", [])) for s in seqs])
        lines.append(f"frames per sequence: min {nf.min()}, median {np.median(nf):.0f}, max {nf.max()}")
        for what, v in (("path length (m)", pl), ("start-goal geodesic (m)", gd)):
            if np.isfinite(v).any():  # generated data only
                lines.append(f"{what}: min {np.nanmin(v):.1f}, median {np.nanmedian(v):.1f}, max {np.nanmax(v):.1f}")
        lines += [
            f"regions visited per sequence: min {nr.min()}, median {np.median(nr):.0f}, max {nr.max()}",
            "floors visited: " + ", ".join(f"{k} floor(s): {v}" for k, v in
                                           sorted(Counter(len(s.get("floors", [])) for s in seqs).items())),
            "categories: " + ", ".join(f"{k}: {v}" for k, v in sorted(Counter(str(s.get("category")) for s in seqs).items())),
            f"scenes: {len({_scene_of(s) for s in seqs})}",
            "",
            f"{'sequence':<28} {'scene':<22} {'frames':>6} {'path m':>7} {'geo m':>6} floors  regions",
        ]
        for s in seqs:
            lines.append(f"{s['id']:<28} {_scene_of(s):<22} {s['num_frames']:>6} {s.get('path_length_m', 0):>7.1f} "
                         f"{s.get('start_goal_geodesic_m', 0):>6.1f} {str(s.get('floors')):<7} {s.get('regions')}")
    skipped = manifest["skipped"]
    lines.append("")
    lines.append(f"skipped: {len(skipped)} sequence(s)")
    by_scene = defaultdict(list)
    for s in skipped:
        by_scene[(str(s["scene_id"]), s["reason"], s["retried"])].append(s["sequence_id"])
    for (scene_id, reason, retried), ids in sorted(by_scene.items()):
        lines.append(f"  {scene_id} ({len(ids)}){' [a rerun retries it]' if retried else ''}: {reason}")
    for e in manifest["errors"]:
        lines.append(f"  error {e['sequence_id']}: {e['reason']}")
    return "\n".join(lines)


@dataclass
class _FrameView:
    """What the pictures need of one frame; images only for the frames picked for drawing."""

    frame_index: int
    cam2world: np.ndarray
    K: np.ndarray
    info: dict
    rgb: Optional[np.ndarray] = None
    depth_m: Optional[np.ndarray] = None


def _contact_indices(n: int) -> np.ndarray:
    return np.unique(np.linspace(0, max(n - 1, 0), min(CONTACT_FRAMES, n)).round().astype(int))


def _read_sequence(dataset: Path, seq: dict) -> list[_FrameView]:
    """Every frame's pose and json; images decoded for at most MAP_FRAMES of them (plus the
    contact-sheet frames), so long 518x392 sequences do not fill the memory."""
    n = int(seq["num_frames"])
    picked = set(np.linspace(0, max(n - 1, 0), min(MAP_FRAMES, n)).round().astype(int)) | set(_contact_indices(n))
    out = []
    for raw in iter_shard(dataset / SHARD_DIR / seq["shard"]):
        sid, idx = split_key(raw["__key__"])
        if sid != seq["id"]:
            continue
        if idx in picked:
            fr = decode_sample(raw)
            out.append(_FrameView(idx, fr.cam2world, fr.K, fr.info, fr.rgb, fr.depth_m))
        else:
            info = json.loads(raw["json"])
            out.append(_FrameView(idx, np.asarray(info["cam2world"], float), np.asarray(info["K"], float), info))
    return out


def _load_trajectory(dataset: Path, seq: dict):
    path = dataset / seq.get("trajectory", f"trajectories/{seq['id']}.npz")
    if not path.is_file():
        return None
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def draw_scene_map(dataset: Path, scene_id: str, seqs: list[dict], frames_by_seq: dict, out_path: Path,
                   camera_height_m: float = 1.4) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    floors = sorted({f for s in seqs for f in s.get("floors", [0])}) or [0]
    fig, axes = plt.subplots(1, len(floors), figsize=(7 * len(floors), 6.5), squeeze=False, sharex=True, sharey=True)
    colours = plt.cm.tab10(np.arange(len(seqs)) % 10)
    # world points seen by the keyframes, per floor (by the keyframe's floor index)
    pts_by_floor = defaultdict(list)
    for s in seqs:
        for fr in frames_by_seq[s["id"]]:
            if fr.depth_m is None:
                continue
            valid = np.flatnonzero(fr.depth_m.reshape(-1) > 0)
            if len(valid) == 0:
                continue
            pick = rng.choice(valid, size=min(MAP_POINTS_PER_FRAME, len(valid)), replace=False)
            world = depth_to_world_points(fr.depth_m, fr.K, fr.cam2world).reshape(-1, 3)[pick]
            floor_y = fr.cam2world[1, 3] - camera_height_m
            # keep what is between knee and head height: walls and furniture, not floor/ceiling
            band = (world[:, 1] > floor_y + 0.3) & (world[:, 1] < floor_y + 1.9)
            pts_by_floor[fr.info.get("floor_index", 0)].append(world[band])
    # per sequence, read once: its planned trajectory and the floor index of each keyframe
    trajs = {s["id"]: _load_trajectory(dataset, s) for s in seqs}
    floor_of = {s["id"]: np.array([fr.info.get("floor_index", 0) for fr in frames_by_seq[s["id"]]]) for s in seqs}
    for ax, f in zip(axes[0], floors):
        pts = np.concatenate(pts_by_floor[f]) if pts_by_floor[f] else np.zeros((0, 3))
        if len(pts):
            ax.scatter(pts[:, 0], pts[:, 2], s=0.3, c="0.35", alpha=0.5, linewidths=0, rasterized=True)
        for s, col in zip(seqs, colours):
            traj, fl = trajs[s["id"]], floor_of[s["id"]]
            frs = [fr for fr, fi in zip(frames_by_seq[s["id"]], fl) if fi == f]
            if not frs:
                continue
            if traj is not None:
                eye = traj["planned_cam2world"][:, :3, 3]
                # dense poses on this floor: those nearest (in path order) to keyframes of it
                if "keyframe_indices" in traj and len(traj["keyframe_indices"]) == len(fl):
                    dense_floor = fl[np.clip(np.searchsorted(traj["keyframe_indices"], np.arange(len(eye))), 0, len(fl) - 1)]
                    eye = np.where((dense_floor == f)[:, None], eye, np.nan)
                ax.plot(eye[:, 0], eye[:, 2], "-", color=col, lw=1.2, label=f"{s['id']} planned")
            kp = np.array([fr.cam2world[:3, 3] for fr in frs])
            fwd = np.array([fr.cam2world[:3, 2] for fr in frs])
            ax.scatter(kp[:, 0], kp[:, 2], s=6, color=col, edgecolors="k", linewidths=0.2, zorder=3,
                       label=f"keyframes ({len(frs)})")
            step = max(1, len(frs) // 25)
            ax.quiver(kp[::step, 0], kp[::step, 2], fwd[::step, 0], fwd[::step, 2], color=col, angles="xy",
                      scale_units="xy", scale=2.5, width=0.003, zorder=4)
            if s.get("start") is not None and traj is not None:
                st, gl = np.asarray(s["start"]), np.asarray(s["goal"])
                if fl[0] == f:
                    ax.plot(st[0], st[2], "*", ms=14, color="limegreen", mec="k", zorder=5, label="start")
                if fl[-1] == f:
                    ax.plot(gl[0], gl[2], "X", ms=11, color="red", mec="k", zorder=5, label="goal")
        ax.set_aspect("equal")
        ax.set_xlabel("world x (m)")
        ax.set_ylabel("world z (m)")
        ax.set_title(f"{scene_id}: floor {f}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(out_path, dpi=110)
    plt.close(fig)


def draw_contact_sheet(seq: dict, frames: list, out_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_index = {f.frame_index: f for f in frames}
    shown = [by_index[i] for i in _contact_indices(len(frames)) if i in by_index and by_index[i].rgb is not None]
    n = len(shown)
    valid = np.concatenate([f.depth_m[f.depth_m > 0] for f in shown]) if shown else np.zeros(0)
    vmax = float(np.percentile(valid, 99)) if valid.size else 1.0
    fig, axes = plt.subplots(2, n, figsize=(2.4 * n, 4.4), squeeze=False)
    for c, fr in enumerate(shown):
        axes[0, c].imshow(fr.rgb)
        axes[0, c].set_title(f"#{fr.frame_index} r{fr.info.get('region_id')} f{fr.info.get('floor_index')}", fontsize=8)
        im = axes[1, c].imshow(np.where(fr.depth_m > 0, fr.depth_m, np.nan), cmap="turbo", vmin=0, vmax=vmax)
        for r in range(2):
            axes[r, c].axis("off")
    fig.colorbar(im, ax=axes[1, :].tolist(), fraction=0.02, label="z-depth (m)")
    fig.suptitle(f"{seq['id']}: {len(frames)} keyframes, {seq.get('path_length_m', 0):.1f} m path, "
                 f"regions {seq.get('regions')}", fontsize=10)
    fig.savefig(out_path, dpi=100)
    plt.close(fig)


def inspect_dataset(dataset_dir, out_dir=None, max_sequences: int = 0) -> Path:
    dataset = Path(dataset_dir)
    manifest = read_manifest(dataset)
    out = Path(out_dir) if out_dir else dataset / "inspect"
    what = "inspect writes its pictures and summaries there"
    remedy = "pass --out DIR to write them elsewhere" if out_dir is None else "choose another --out DIR"
    with manifest_mod.writing(out, what, remedy):  # up front, not after reading every shard
        out.mkdir(parents=True, exist_ok=True)
    manifest_mod.check_writable(out, what, remedy)
    text = summarize(manifest)
    print(text)
    atomic_write_text(out / "summary.txt", text + "\n")
    seqs = manifest["sequences"][:max_sequences] if max_sequences > 0 else manifest["sequences"]
    by_scene = defaultdict(list)
    for s in seqs:
        by_scene[_scene_of(s)].append(s)
    cam_h = float(((manifest.get("config") or {}).get("trajectory") or {}).get("camera_height_m", 1.4))
    for scene_id, scene_seqs in by_scene.items():
        frames = {s["id"]: _read_sequence(dataset, s) for s in scene_seqs}
        draw_scene_map(dataset, scene_id, scene_seqs, frames, out / f"map_{_file_stem(scene_id)}.png", cam_h)
        for s in scene_seqs:
            draw_contact_sheet(s, frames[s["id"]], out / f"contact_{_file_stem(s['id'])}.png")
    # the distributions of issue 14's targets (datagen.quality): quality.txt and quality.png
    from .quality import format_quality, plot_quality, sequence_quality, summarize_quality

    quality = [sequence_quality(dataset, s, max_image_frames=QUALITY_IMAGE_FRAMES)
               for s in progress(seqs, desc="quality")]
    qtext = format_quality(summarize_quality(quality))
    print(qtext)
    atomic_write_text(out / "quality.txt", qtext + "\n")
    plot_quality(quality, out / "quality.png")
    log.info("pictures in %s", out)
    return out
