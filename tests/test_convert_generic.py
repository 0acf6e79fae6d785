"""Converters of the two generic fine-tuning layouts (plain folder, TUM RGB-D): a fixture tree
with known images, depths, poses and intrinsics round-trips exactly through the shards; bad
frames are skipped and counted."""
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from convert_fixtures import (Expect, check_round_trip, frame, random_K, random_depth, random_pose, random_rgb, W,
                              write_depth_mm, write_jpg, write_npy, write_png_rgb)
from training.data.convert import convert_dataset


def build_folder(root: Path, rng) -> Expect:
    exp = Expect()
    # seq "a": jpg + mm png depth, one K line, 3x4 poses; frame "3" has no depth file.
    d = root / "a"
    K = random_K(rng)
    (d).mkdir(parents=True)
    (d / "intrinsics.txt").write_text("# fx fy cx cy\n" + " ".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])) + "\n")
    lines, frames = [], []
    for i, stem in enumerate(["1", "2", "3", "10"]):  # natural order: 10 after 3
        T = random_pose(rng)
        rgb = random_rgb(rng)
        info = write_jpg(d / "rgb" / f"{stem}.jpg", rgb)
        lines.append(stem + " " + " ".join(repr(float(v)) for v in T[:3].reshape(-1)))
        if stem == "3":
            continue
        depth = write_depth_mm(d / "depth" / f"{stem}.png", random_depth(rng))
        frames.append(frame(stem, info, depth, K, T, depth_member="depth.png"))
    (d / "poses.txt").write_text("\n".join(lines) + "\n")
    exp.sequences["folder-a"] = frames
    exp.bad["folder-a"] = {"missing_file": 1}
    # seq "b": png rgb + npy depth, per-frame K, 4x4 poses; frame_01 has a NaN pose,
    # frame_03 an all-invalid depth.
    d = root / "b"
    d.mkdir()
    lines, klines, frames = [], [], []
    for i in range(5):
        stem = f"frame_{i:02d}"
        T, K = random_pose(rng), random_K(rng)
        if i == 1:
            T[0, 3] = np.nan
        depth_m = random_depth(rng) if i != 3 else np.zeros((12, 16), np.float32)
        info = write_png_rgb(d / "rgb" / f"{stem}.png", random_rgb(rng))
        depth = write_npy(d / "depth" / f"{stem}.npy", depth_m)
        lines.append(stem + " " + " ".join(repr(float(v)) for v in T.reshape(-1)))
        klines.append(stem + " " + " ".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])))
        if i not in (1, 3):
            frames.append(frame(stem, info, depth, K, T, depth_member="depth.npy"))
    (d / "poses.txt").write_text("\n".join(lines) + "\n")
    (d / "intrinsics.txt").write_text("\n".join(klines) + "\n")
    exp.sequences["folder-b"] = frames
    exp.bad["folder-b"] = {"nonfinite_pose": 1, "empty_depth": 1}
    return exp


def test_folder_round_trip(tmp_path):
    exp = build_folder(tmp_path / "src", np.random.default_rng(1))
    convert_dataset("folder", tmp_path / "src", tmp_path / "out")
    check_round_trip(tmp_path / "out", exp)


def test_folder_single_sequence_root_and_non_metric(tmp_path):
    exp = build_folder(tmp_path / "src", np.random.default_rng(2))
    convert_dataset("folder", tmp_path / "src" / "b", tmp_path / "out", non_metric=True)
    exp.sequences.pop("folder-a")
    exp.metric = False
    check_round_trip(tmp_path / "out", exp)


def build_tum(root: Path, rng) -> Expect:
    exp = Expect()
    defaults = {"freiburg1": (517.3, 516.5, 318.6, 255.3), "freiburg3": (535.4, 539.2, 320.1, 247.6)}
    for name, fr in (("rgbd_dataset_freiburg1_xyz", "freiburg1"), ("rgbd_dataset_freiburg3_office", "freiburg3")):
        d = root / name
        fx, fy, cx, cy = defaults[fr]
        # the defaults are for 640x480; the 16x12 images get them scaled by 1/40 (pixel centres
        # at integers: an image edge at -0.5 maps to -0.5)
        s = W / 640
        K = np.array([[fx * s, 0, (cx + 0.5) * s - 0.5], [0, fy * s, (cy + 0.5) * s - 0.5], [0, 0, 1.0]])
        rgb_lines, depth_lines, gt_lines, frames = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"], []
        t0 = 1305031452.0
        for i in range(5):
            t = t0 + 0.1 * i
            stem = f"{t:.6f}"
            info = write_png_rgb(d / "rgb" / f"{stem}.png", random_rgb(rng))
            rgb_lines.append(f"{stem} rgb/{stem}.png")
            # depth 8 ms after the colour image; frame 2's depth 30 ms after (too far)
            td = t + (0.030 if i == 2 else 0.008)
            raw = np.round(random_depth(rng) * 5000).astype(np.uint16)
            (d / "depth").mkdir(exist_ok=True)
            import cv2
            cv2.imwrite(str(d / "depth" / f"{td:.6f}.png"), raw)
            depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
            # ground truth 5 ms before; none for frame 0 (before the mocap trajectory starts)
            q = Rotation.random(random_state=int(rng.integers(1 << 30))).as_quat()  # x y z w
            tr = rng.normal(size=3)
            if i != 0:
                gt_lines.append(f"{t - 0.005:.4f} " + " ".join(f"{v:.6f}" for v in (*tr, *q)))
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat(np.round(q, 6)).as_matrix()
            T[:3, 3] = np.round(tr, 6)
            if i not in (0, 2):
                frames.append(frame(stem, info, raw.astype(np.float32) / np.float32(5000), K, T,
                                    depth_member="depth.npy", timestamp=float(stem)))
        (d / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
        (d / "depth.txt").write_text("\n".join(depth_lines) + "\n")
        (d / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
        sid = f"tum-{name}"
        exp.sequences[sid] = frames
        exp.bad[sid] = {"missing_file": 1, "missing_pose": 1}
    # a sequence with no intrinsics default and no --intrinsics: skipped whole, with a reason
    d = root / "my_sequence"
    d.mkdir()
    for f in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        (d / f).write_text("# empty\n")
    exp.skipped.append("tum-my_sequence")
    return exp


def test_tum_round_trip(tmp_path):
    exp = build_tum(tmp_path / "src", np.random.default_rng(3))
    manifest = convert_dataset("tum", tmp_path / "src", tmp_path / "out")
    check_round_trip(tmp_path / "out", exp)
    assert "--intrinsics" in [s for s in manifest["skipped"] if s["sequence_id"] == "tum-my_sequence"][0]["reason"]


def test_tum_intrinsics_option(tmp_path):
    exp = build_tum(tmp_path / "src", np.random.default_rng(4))
    convert_dataset("tum", tmp_path / "src" / "rgbd_dataset_freiburg3_office", tmp_path / "out", intrinsics="20 21 7.5 5.5")
    K = np.array([[20, 0, 7.5], [0, 21, 5.5], [0, 0, 1.0]])
    exp.sequences = {"tum-rgbd_dataset_freiburg3_office": [dict(f, K=K) for f in exp.sequences["tum-rgbd_dataset_freiburg3_office"]]}
    exp.skipped = []
    check_round_trip(tmp_path / "out", exp)
