"""`python -m datagen validate DATASET`: read every shard and check it against the manifest.

Per shard: its size and sha256 match the manifest's `shard_digests` where it records them (any
byte changed since it was written). Per frame: every member decodes completely and without a
decoder warning (datagen.shards.decode_sample(strict=True): libjpeg only warns about a JPEG
with overwritten bytes and returns an image anyway), its key belongs to the sequence
the manifest puts in that shard and frames come in order; width, height and K match the
manifest; cam2world (and the stored planned pose) is rigid with an orthonormal rotation; depth
is finite and its valid values lie in the configured range. Between consecutive keyframes the
depth must agree by reprojection: pixels of frame i, unprojected with its depth and pose and
projected into frame i+1, must land on frame i+1's depth (bilinear, relative tolerance) for most
pixels that stay in view. A wrong pose or a depth that is not z-depth fails this check.
Datasets converted from real sources (generator other than datagen) get the format checks only:
their K may change per frame and their depth and poses are what the source published.
Returns the problems, each naming the shard and sample; the CLI exits non-zero if any.
Must not import torch.
"""
from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

import numpy as np

from slamformer.core.geometry import depth_to_world_points, project_points
from slamformer.core.logs import progress

from .shards import (SHARD_DIR, ShardFormatError, decode_sample, iter_shard, read_manifest, sample_key, shard_damage,
                     split_key)

log = logging.getLogger(__name__)

REPROJ_REL_TOL = 0.02  # relative to the next frame's depth
REPROJ_ABS_TOL = 0.005  # metres, for the millimetre quantisation of depth.png
REPROJ_MIN_AGREE = 0.97  # share of the non-occluded co-visible pixels that must agree, per pair
REPROJ_MIN_MEDIAN_AGREE = 0.99  # median over a sequence's pairs (correct poses: ~1.0)
REPROJ_MIN_OVERLAP = 0.05  # below this shared view a pair is not compared
MAX_PROBLEMS_PER_SEQUENCE = 5


def _rigid_problem(T: np.ndarray, what: str) -> str | None:
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return f"{what} is not a finite 4x4 matrix"
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > 1e-6:
        return f"{what} rotation is not orthonormal (max |R^T R - I| = {err:.2e})"
    if abs(np.linalg.det(R) - 1) > 1e-6:
        return f"{what} rotation has determinant {np.linalg.det(R):.6f}, not +1"
    if not np.allclose(T[3], [0, 0, 0, 1]):
        return f"{what} last row is {T[3].tolist()}, not [0, 0, 0, 1]"
    return None


def _neighbour_range(depth: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Min and max depth of the four pixels around each uv (N, 2), and where all four are
    valid. A bracket rather than an interpolation: at a depth edge an interpolated value lies
    on neither surface, while a correct projection always lies within the bracket."""
    h, w = depth.shape
    u, v = uv[:, 0], uv[:, 1]
    ok = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
    u0 = np.clip(np.floor(np.where(ok, u, 0)).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(np.where(ok, v, 0)).astype(int), 0, h - 2)
    n = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]], axis=1)
    ok &= (n > 0).all(axis=1)
    return n.min(axis=1), n.max(axis=1), ok


def reprojection_agreement(depth_a, K_a, T_a, depth_b, K_b, T_b) -> tuple[float, float]:
    """(share of frame a's valid pixels that project inside frame b's valid depth, share of
    the non-occluded ones whose projected z agrees with frame b's depth).

    A point of a that lands behind b's surface (z beyond the depth of b's four neighbouring
    pixels) is occluded in b by something nearer (a door frame passing by) and is not counted;
    one that lands in front of it means b sees through a surface a saw, which correct poses and
    z-depth never produce. Measured on the procedural scenes: correct poses agree on >= 99.7 %
    of such pixels at 64x48 to 160x120; a pose 3 degrees off typically on 60-90 %."""
    pts = depth_to_world_points(depth_a, K_a, T_a).reshape(-1, 3)
    pts = pts[np.asarray(depth_a).reshape(-1) > 0]
    if len(pts) == 0:
        return 0.0, 0.0
    uv, z = project_points(pts, K_b, T_b)
    lo, hi, ok = _neighbour_range(np.asarray(depth_b, np.float64), uv)
    ok &= z > 0
    overlap = float(ok.mean())
    if not ok.any():
        return overlap, 0.0
    z, lo, hi = z[ok], lo[ok], hi[ok]
    tol = REPROJ_REL_TOL * lo + REPROJ_ABS_TOL
    visible = z <= hi + tol
    agree = visible & (z >= lo - tol)
    return overlap, float(agree.sum() / max(visible.sum(), 1))


def validate_sequence(dataset_dir: Path, seq: dict, limits: dict) -> list[str]:
    problems: list[str] = []
    shard = Path(dataset_dir) / SHARD_DIR / seq["shard"]
    if not shard.is_file():
        return [f"{shard}: shard of sequence '{seq['id']}' is missing"]
    # generated data has one camera per sequence; converted data keeps each source frame's own
    K_manifest = np.asarray(seq["K"]) if limits["synthetic"] and seq.get("K") is not None else None
    expected = 0
    count = 0
    prev = None
    seen_other_after = False
    agreements: list[float] = []
    try:
        for raw in iter_shard(shard):
            if len(problems) >= MAX_PROBLEMS_PER_SEQUENCE:
                problems.append(f"{shard.name}: sequence '{seq['id']}': further checks stopped")
                return problems
            where = f"{shard.name}: sample '{raw['__key__']}'"
            try:
                sequence_id, frame_index = split_key(raw["__key__"])
            except ShardFormatError as exc:
                problems.append(f"{shard.name}: {exc}")
                continue
            if sequence_id != seq["id"]:  # another sequence's frame: checked (once) with that sequence
                if expected:
                    seen_other_after = True
                continue
            if seen_other_after:
                problems.append(f"{where}: sequence '{seq['id']}' is interrupted by another sequence in its shard")
            if frame_index != expected:
                problems.append(f"{where}: frame {frame_index} out of order (expected {expected})")
            expected = frame_index + 1
            count += 1
            try:
                fr = decode_sample(raw, strict=True)
            except ShardFormatError as exc:  # counted above: the frame is there, but unusable
                problems.append(str(exc))
                prev = None
                continue
            frame_problems = [f"{where}: {p}" for p in _frame_problems(fr, seq, K_manifest, limits)]
            problems += frame_problems
            if prev is not None and not frame_problems and limits["reprojection"]:
                overlap, agree = reprojection_agreement(prev.depth_m, prev.K, prev.cam2world, fr.depth_m, fr.K, fr.cam2world)
                # too little shared view (a sharp turn at a door) leaves nothing to compare
                if overlap >= REPROJ_MIN_OVERLAP:
                    agreements.append(agree)
                    if agree < REPROJ_MIN_AGREE:
                        problems.append(f"{where}: depth disagrees with the previous keyframe "
                                        f"'{sample_key(prev.sequence_id, prev.frame_index)}' by reprojection "
                                        f"({agree:.1%} of co-visible pixels agree, need {REPROJ_MIN_AGREE:.0%})")
            prev = None if frame_problems else fr
    except ShardFormatError as exc:
        problems.append(str(exc))
    if agreements and np.median(agreements) < REPROJ_MIN_MEDIAN_AGREE:
        problems.append(f"{shard.name}: sequence '{seq['id']}': consecutive keyframes agree by reprojection on a median "
                        f"{np.median(agreements):.0%} of co-visible pixels (need {REPROJ_MIN_MEDIAN_AGREE:.0%}): wrong poses or depth?")
    if count != seq["num_frames"]:
        problems.append(f"{shard.name}: sequence '{seq['id']}' has {count} frames, the manifest says {seq['num_frames']}")
    return problems


def _frame_problems(fr, seq: dict, K_manifest, limits: dict) -> list[str]:
    out = []
    info = fr.info
    h, w = fr.depth_m.shape
    manifest_size = (w, h) if seq.get("sizes_vary") else (seq.get("width", w), seq.get("height", h))
    if (info.get("width"), info.get("height")) != (w, h) or manifest_size != (w, h):
        out.append(f"size {w}x{h} does not match the json ({info.get('width')}x{info.get('height')}) "
                   f"or the manifest ({seq.get('width')}x{seq.get('height')})")
    if K_manifest is not None and not np.allclose(fr.K, K_manifest, atol=1e-9):
        out.append(f"K {fr.K.tolist()} differs from the manifest's {K_manifest.tolist()}")
    for T, what in ((fr.cam2world, "cam2world"), (info.get("planned_cam2world"), "planned_cam2world")):
        if T is None:
            if what == "planned_cam2world" and limits["synthetic"]:
                out.append("no planned_cam2world (synthetic frames store the unperturbed pose)")
            continue
        p = _rigid_problem(np.asarray(T, float), what)
        if p:
            out.append(p)
    if limits["synthetic"] and "perturbation" not in info:
        out.append("no perturbation record")
    if not isinstance(info.get("is_keyframe"), bool):
        out.append("is_keyframe missing or not a boolean")
    d = fr.depth_m
    if not np.isfinite(d).all() or (d < 0).any():
        out.append("depth holds negative or non-finite values")
    valid = d > 0
    if valid.any():
        lo, hi = float(d[valid].min()), float(d[valid].max())
        if lo < limits["min_depth_m"] - 1e-3 or hi > limits["max_depth_m"] + 1e-3:
            out.append(f"valid depth range [{lo:.3f}, {hi:.3f}] m outside [{limits['min_depth_m']}, {limits['max_depth_m']}] m")
    frac = float(valid.mean())
    if frac < limits["min_valid_fraction"]:
        out.append(f"only {frac:.0%} of the depth is valid (need {limits['min_valid_fraction']:.0%})")
    return out


def validate_dataset(dataset_dir, max_sequences: int = 0) -> list[str]:
    """All problems found (empty = valid)."""
    dataset_dir = Path(dataset_dir)
    try:
        manifest = read_manifest(dataset_dir)
    except ShardFormatError as exc:
        return [str(exc)]
    synthetic = manifest["generator"].get("name") == "datagen"
    perturb = (manifest["config"].get("perturb") or {}) if synthetic else {}
    limits = {
        "synthetic": synthetic,
        # Converted real data holds what its source published (sensor noise, unordered photo
        # collections, depth far beyond a room): its frames are checked for format, finite
        # values and rigid poses, not for reprojection agreement or a depth range.
        "reprojection": synthetic,
        # the generator stores depth beyond max_depth_m as invalid; below min_depth_m is allowed
        # (only the valid fraction counts it) but nothing can be nearer than ~1 cm to a camera
        # kept min_clearance_m from geometry
        "min_depth_m": 0.01 if synthetic else 0.0,
        "max_depth_m": float(perturb.get("max_depth_m", 65.535)) if synthetic else float("inf"),
        "min_valid_fraction": max(0.0, float(perturb.get("min_valid_depth_fraction", 0.0)) - 0.01),
    }
    sequences = manifest["sequences"][:max_sequences] if max_sequences > 0 else manifest["sequences"]
    ids = Counter(s["id"] for s in manifest["sequences"])
    problems = [f"manifest: sequence id '{i}' listed more than once" for i in sorted(i for i, n in ids.items() if n > 1)]
    digests = manifest.get("shard_digests") or {}
    compared = set()
    for seq in progress(sequences, desc="validate"):
        shard, recorded = seq["shard"], digests.get(seq["shard"])
        if recorded and shard not in compared:
            compared.add(shard)
            path = dataset_dir / SHARD_DIR / shard
            problem = shard_damage(path, recorded.get("bytes"), recorded.get("sha256"))
            if problem and problem != "missing":  # a missing shard is named per sequence below
                problems.append(f"{path}: {problem} (the manifest's shard_digests)")
        problems += validate_sequence(dataset_dir, seq, limits)
    return problems
