"""Writing a SLAM run's results (all writes atomic):

- `trajectory.txt`: TUM format `timestamp tx ty tz qx qy qz qw`, camera-to-world, one line per
  keyframe (or per frame), quaternion x y z w with w >= 0;
- `points.ply`: binary PLY, float32 xyz + uint8 RGB, keeping points whose confidence is at or
  above the `conf_percentile`-th percentile over all keyframes together (demo.py:462-474),
  optionally voxel-downsampled (mean position and colour per voxel);
- `keyframes.npz`: frame_indices, timestamps, cam2world, K (estimated, network resolution),
  image_size, input_size (+ points, conf, colors with `dense_npz`);
- `summary.json`: counts, timings, memory, cache size and the resolved config;
- `preview.png`: a top-down (x-z) view of the points and the keyframe trajectory.
Imports numpy (matplotlib lazily for the PNG) and slamformer.core.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from slamformer.core.geometry import matrix_to_quat_xyzw
from slamformer.core.io import atomic_path, atomic_write_json, atomic_write_text


def tum_lines(timestamps: np.ndarray, cam2world: np.ndarray) -> str:
    q = matrix_to_quat_xyzw(cam2world[:, :3, :3])
    t = cam2world[:, :3, 3]
    # Positions with 10 significant digits: the network's output scale is arbitrary (a random or
    # young model predicts millimetre baselines), fixed decimals would lose the trajectory.
    return "".join(f"{ts:.6f} {x[0]:.10g} {x[1]:.10g} {x[2]:.10g} {qq[0]:.10f} {qq[1]:.10f} {qq[2]:.10f} {qq[3]:.10f}\n"
                   for ts, x, qq in zip(timestamps, t, q))


def write_tum(path: str | Path, timestamps: np.ndarray, cam2world: np.ndarray) -> None:
    atomic_write_text(path, "# timestamp tx ty tz qx qy qz qw (camera-to-world)\n" + tum_lines(timestamps, cam2world))


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (n,), cam2world (n, 4, 4)) of a TUM trajectory file."""
    from slamformer.core.geometry import quat_xyzw_to_matrix
    rows = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        vals = line.replace(",", " ").split()
        if len(vals) != 8:
            raise ValueError(f"{path}:{lineno}: expected 8 values (timestamp tx ty tz qx qy qz qw), got {len(vals)}")
        rows.append([float(v) for v in vals])
    if not rows:
        raise ValueError(f"{path}: no poses")
    a = np.array(rows)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = quat_xyzw_to_matrix(a[:, 4:8])
    T[:, :3, 3] = a[:, 1:4]
    return a[:, 0], T


def confident_points(points: np.ndarray, conf: np.ndarray, colors: np.ndarray, percentile: float):
    """(points (M, 3), colors (M, 3)) of all keyframes with conf >= the global percentile."""
    c = conf.reshape(-1)
    finite = np.isfinite(c) & np.isfinite(points.reshape(-1, 3)).all(axis=1)
    threshold = np.percentile(c[finite], percentile) if percentile > 0 and finite.any() else -np.inf
    keep = finite & (c >= threshold)
    return points.reshape(-1, 3)[keep], colors.reshape(-1, 3)[keep]


def voxel_downsample(points: np.ndarray, colors: np.ndarray, voxel: float):
    """Mean point and colour per occupied voxel of edge `voxel`."""
    if voxel <= 0 or len(points) == 0:
        return points, colors
    cells = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    csum = np.zeros((len(counts), 3))
    np.add.at(csum, inverse, colors.astype(np.float64))
    return (sums / counts[:, None]).astype(np.float32), np.round(csum / counts[:, None]).astype(np.uint8)


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray) -> None:
    n = len(points)
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {n}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n").encode()
    rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["r"], rec["g"], rec["b"] = colors[:, 0], colors[:, 1], colors[:, 2]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            f.write(rec.tobytes())


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read back a PLY written by `write_ply`: (points (n, 3) float32, colors (n, 3) uint8)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int([ln for ln in data[:end].decode().splitlines() if ln.startswith("element vertex")][0].split()[-1])
    rec = np.frombuffer(data[end:], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")], count=n)
    return np.stack([rec["x"], rec["y"], rec["z"]], 1), np.stack([rec["r"], rec["g"], rec["b"]], 1)


def write_npz(path: str | Path, arrays: dict) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)


def plot_top_down(ax, points: np.ndarray | None, colors: np.ndarray | None, trajectories: dict, max_points: int = 40_000,
                  seed: int = 0) -> None:
    """Points and trajectories on the x-z plane (the ground plane of a Y-up world, and of an
    OpenCV camera-0 frame). trajectories: {label: (positions (n, 3), matplotlib style)}."""
    if points is not None and len(points):
        idx = np.random.default_rng(seed).choice(len(points), min(len(points), max_points), replace=False)
        ax.scatter(points[idx, 0], points[idx, 2], s=0.3, c=colors[idx] / 255.0 if colors is not None else "0.6",
                   linewidths=0, rasterized=True)
    for label, (xyz, style) in trajectories.items():
        ax.plot(xyz[:, 0], xyz[:, 2], style, label=label, lw=1.2, ms=2.5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set(xlabel="x", ylabel="z")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)


def save_figure(fig, path: str | Path) -> None:
    import io
    from slamformer.core.io import atomic_write_bytes
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())


def write_preview(path: str | Path, points: np.ndarray, colors: np.ndarray, cam2world: np.ndarray, title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 6))
    plot_top_down(ax, points, colors, {"keyframes": (cam2world[:, :3, 3], "r.-")})
    ax.set_title(title or f"{len(cam2world)} keyframes, {len(points)} points (top-down, network frame)")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def write_outputs(out_dir: str | Path, result, cfg, config_dict: dict, extra: dict | None = None) -> dict:
    """All four outputs of a run into out_dir; returns the summary written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.output.per_frame_poses and result.frames is not None:
        write_tum(out / "trajectory.txt", result.frames["timestamps"], result.frames["cam2world"])
    else:
        write_tum(out / "trajectory.txt", result.timestamps, result.cam2world)
    pts, cols = confident_points(result.points, result.conf, result.colors, cfg.output.conf_percentile)
    pts, cols = voxel_downsample(pts, cols, cfg.output.voxel_size_m)
    write_ply(out / "points.ply", pts, cols)
    arrays = {"frame_indices": result.frame_indices, "timestamps": result.timestamps, "cam2world": result.cam2world,
              "K": result.K, "image_size": np.array(result.image_size), "input_size": np.array(result.input_size)}
    if cfg.output.dense_npz:
        arrays.update(points=result.points, conf=result.conf, colors=result.colors)
    write_npz(out / "keyframes.npz", arrays)
    write_preview(out / "preview.png", pts, cols, result.cam2world)
    summary = dict(result.stats)
    summary["points_written"] = int(len(pts))
    summary["image_size"] = list(result.image_size)
    summary["input_size"] = list(result.input_size)
    summary.update(extra or {})
    summary["config"] = config_dict
    atomic_write_json(out / "summary.json", summary)
    return summary
