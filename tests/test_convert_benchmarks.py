"""Converters of the evaluation benchmarks' raw layouts (7-Scenes, NICE-SLAM's Replica).

Each fixture is written in the layout's own encoding from known values: a rigid trajectory
with non-symmetric rotations and non-zero translations (a transposed, inverted or column-major
reading gives other matrices), depth in metres quantised as the dataset does (7-Scenes:
millimetres, 65535 = invalid; Replica: 6553.5 units per metre, 0 = invalid; wrong scales are
factors of 5 or more off). The converted shards are read back through the training reader
(`training.data.reader`) and every frame's pose, K, depth (within half a quantisation step),
timestamp (the frame number) and rgb must equal what was written; bad frames are counted."""
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.shards import decode_sample, read_manifest
from training.data.config import SourceConfig
from training.data.convert import ConvertError, convert_dataset
from training.data.convert.__main__ import main as convert_main
from training.data.reader import ShardReader, index_source

SEVEN_SIZE, REPLICA_SIZE = (640, 480), (1200, 680)
SEVEN_K = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
REPLICA_K = np.array([[600.0, 0, 599.5], [0, 600.0, 339.5], [0, 0, 1]])


# ---------------------------------------------------------------- fixture values
def trajectory(rng, n: int) -> list[np.ndarray]:
    """A smooth rigid camera path. Rotation angles stay in [0.6, 2.4] rad, away from 0 and pi
    where a rotation is symmetric, and the camera is away from the origin: a transposed or
    inverted reading gives another matrix."""
    axis, angle, t = rng.normal(size=3), 1.5, rng.uniform(-2, 2, 3)
    poses = []
    for _ in range(n):
        axis = axis / np.linalg.norm(axis)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(axis * angle).as_matrix()
        T[:3, 3] = t
        R = T[:3, :3]
        assert np.abs(R - R.T).max() > 0.3 and np.abs(T - np.linalg.inv(T)).max() > 0.3
        poses.append(T)
        axis = axis + rng.normal(scale=0.1, size=3)
        angle = float(np.clip(angle + rng.uniform(-0.15, 0.15), 0.6, 2.4))
        t = t + rng.normal(scale=0.3, size=3)
    return poses


def depth_image(rng, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """(depth in metres, invalid mask): 0.3-9 m, about 5 % of the pixels invalid."""
    depth = rng.uniform(0.3, 9.0, (h, w))
    invalid = rng.random((h, w)) < 0.05
    invalid[0, 0] = True
    return depth, invalid


def seven_scenes_number(v: float) -> str:
    """A pose entry as the release writes it: 8 significant digits, 3-digit exponent."""
    if not np.isfinite(v):
        return str(v)
    mantissa, exponent = f"{v:.7e}".split("e")
    return f"{mantissa}e{int(exponent):+04d}"


# ---------------------------------------------------------------- layouts
def write_7scenes_seq(d: Path, rng, n_frames: int, size=SEVEN_SIZE, bad: dict | None = None,
                      numbers: range | None = None) -> list[dict]:
    """frame-NNNNNN.{color.png,depth.png,pose.txt} in `d` for frame `numbers` (default 0..n-1);
    returns the frames the converter must keep. `bad`: position -> no_color | no_depth | no_pose |
    nan_pose | short_pose | all_invalid."""
    d.mkdir(parents=True, exist_ok=True)
    w, h = size
    want = []
    numbers = numbers or range(n_frames)
    for i, (n, T) in enumerate(zip(numbers, trajectory(rng, n_frames))):
        stem, kind = f"frame-{n:06d}", (bad or {}).get(i)
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        depth, invalid = depth_image(rng, w, h)
        if kind == "all_invalid":
            invalid[:] = True
        raw = np.round(depth * 1000).astype(np.uint16)
        raw[invalid] = 65535
        if kind != "no_color":
            cv2.imwrite(str(d / f"{stem}.color.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        if kind != "no_depth":
            cv2.imwrite(str(d / f"{stem}.depth.png"), raw)
        if kind == "nan_pose":
            T = T.copy()
            T[1, 2] = np.nan
        rows = ["\t".join(seven_scenes_number(v) for v in row) + "\t" for row in T]
        if kind == "short_pose":
            rows = rows[:3]
        if kind != "no_pose":
            (d / f"{stem}.pose.txt").write_text("\n".join(rows) + "\n")
        if kind is None:
            written = np.array([[float(seven_scenes_number(v)) for v in row] for row in T])
            want.append({"name": stem, "timestamp": float(n), "rgb": rgb, "depth": depth, "invalid": invalid,
                         "cam2world": written})
    return want


def write_replica_scene(d: Path, rng, n_frames: int, size=REPLICA_SIZE, bad: dict | None = None,
                        first: int = 0) -> list[dict]:
    """results/frameNNNNNN.jpg, results/depthNNNNNN.png and traj.txt in `d`, frames numbered from
    `first` (traj.txt still has a line for every frame number from 0, as in the release); returns
    the frames the converter must keep. `bad`: frame number -> no_color | no_depth | nan_pose |
    no_line (the last frames only: traj.txt ends before them)."""
    (d / "results").mkdir(parents=True, exist_ok=True)
    w, h = size
    lines, want = [], []
    for n, T in enumerate(trajectory(rng, n_frames)):
        kind = (bad or {}).get(n)
        if n < first:  # a frame whose files are not there at all: not a frame of the sequence
            lines.append(" ".join(f"{v:.18e}" for v in T.reshape(-1)))
            continue
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        depth, invalid = depth_image(rng, w, h)
        raw = np.round(depth * 6553.5).astype(np.uint16)
        raw[invalid] = 0
        if kind != "no_color":
            (d / "results" / f"frame{n:06d}.jpg").write_bytes(jpg.tobytes())
        if kind != "no_depth":
            cv2.imwrite(str(d / "results" / f"depth{n:06d}.png"), raw)
        if kind == "nan_pose":
            T = T.copy()
            T[0, 1] = np.nan
        if kind != "no_line":
            lines.append(" ".join(f"{v:.18e}" for v in T.reshape(-1)))  # row-major, as numpy.savetxt writes
        if kind is None:
            want.append({"name": f"frame{n:06d}", "timestamp": float(n), "rgb_bytes": jpg.tobytes(), "depth": depth,
                         "invalid": invalid, "cam2world": T})
    (d / "traj.txt").write_text("\n".join(lines) + "\n")
    return want


# ---------------------------------------------------------------- readback
def read_converted(out: Path) -> tuple[dict, dict[str, list[tuple[dict, object]]]]:
    """(manifest, {sequence id: [(raw sample, decoded frame), ...]}) through the training reader."""
    reader = ShardReader()
    seqs = {}
    for rec in index_source(SourceConfig(name="bench", paths=[str(out)], num_views=1)):
        raw = reader.read_raw(rec.shard, rec.sequence_id, range(rec.num_frames))
        seqs[rec.sequence_id] = [(s, decode_sample(s)) for s in raw]
    return read_manifest(out), seqs


def check_sequence(got: list, want: list[dict], K: np.ndarray, size: tuple[int, int], depth_step: float) -> None:
    assert len(got) == len(want)
    for index, (w, (sample, f)) in enumerate(zip(want, got)):
        assert f.frame_index == index and f.info["source_name"] == w["name"]
        assert f.info["timestamp"] == w["timestamp"]
        np.testing.assert_allclose(f.cam2world, w["cam2world"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(f.K, K, rtol=0, atol=1e-12)
        assert (f.info["width"], f.info["height"]) == size and f.rgb.shape == (size[1], size[0], 3)
        if "rgb_bytes" in w:
            assert sample["rgb.jpg"] == w["rgb_bytes"]  # copied through
        else:
            assert np.array_equal(f.rgb, w["rgb"])
        assert f.depth_m.dtype == np.float32
        assert (f.depth_m[w["invalid"]] == 0).all()
        valid = ~w["invalid"]
        assert (f.depth_m[valid] > 0).all()
        # within half a step of the encoding (plus float32 rounding of metres up to 9 m)
        assert np.abs(f.depth_m[valid] - w["depth"][valid]).max() <= depth_step / 2 + 1e-6


def scaled_K(K: np.ndarray, s: float) -> np.ndarray:
    """K for an image resized by s (pixel centres at integers: an edge at -0.5 stays there)."""
    return np.array([[K[0, 0] * s, 0, (K[0, 2] + 0.5) * s - 0.5], [0, K[1, 1] * s, (K[1, 2] + 0.5) * s - 0.5], [0, 0, 1]])


# ---------------------------------------------------------------- 7-Scenes
@pytest.mark.slow
def test_sevenscenes_round_trip(tmp_path):
    rng = np.random.default_rng(11)
    src = tmp_path / "7scenes"
    want = {"7scenes-chess-seq-01": write_7scenes_seq(src / "chess" / "seq-01", rng, 3),
            # a subsampled copy (every 5th frame from 10): timestamps are the frame numbers, not positions
            "7scenes-chess-seq-02": write_7scenes_seq(src / "chess" / "seq-02", rng, 2, numbers=range(10, 20, 5)),
            "7scenes-fire-seq-01": write_7scenes_seq(src / "fire" / "seq-01", rng, 2)}
    (src / "chess" / "seq-03.zip").write_bytes(b"PK")  # a not-unzipped download beside them: ignored
    manifest = convert_dataset("sevenscenes", src, tmp_path / "out")
    manifest, seqs = read_converted(tmp_path / "out")
    assert manifest["metric"] is True and manifest["bad_frame_counts"] == {}
    assert sorted(seqs) == sorted(want)
    entries = {e["id"]: e for e in manifest["sequences"]}
    for sid, frames in want.items():
        check_sequence(seqs[sid], frames, SEVEN_K, SEVEN_SIZE, depth_step=1e-3)
        assert entries[sid]["scene_id"] == sid.split("-")[1]
        assert all("depth.png" in s for s, _ in seqs[sid])  # millimetres, 65535 rewritten as 0


def test_sevenscenes_roots_sequence_filter_and_intrinsics(tmp_path):
    rng = np.random.default_rng(12)
    src = tmp_path / "7scenes"
    small = (64, 48)  # the 640x480 aspect ratio: the default K is scaled by 0.1
    seq01 = write_7scenes_seq(src / "chess" / "seq-01", rng, 2, size=small)
    write_7scenes_seq(src / "chess" / "seq-02", rng, 2, size=small)
    heads = write_7scenes_seq(src / "heads" / "seq-01", rng, 2, size=small)
    # the peers' convention, seq-01 of each scene
    convert_dataset("sevenscenes", src, tmp_path / "seq01", sequences="seq-01")
    _, seqs = read_converted(tmp_path / "seq01")
    assert sorted(seqs) == ["7scenes-chess-seq-01", "7scenes-heads-seq-01"]
    check_sequence(seqs["7scenes-heads-seq-01"], heads, scaled_K(SEVEN_K, 0.1), small, depth_step=1e-3)
    # a scene folder, and one sequence folder, as the root
    convert_dataset("sevenscenes", src / "chess", tmp_path / "chess")
    assert sorted(read_converted(tmp_path / "chess")[1]) == ["7scenes-chess-seq-01", "7scenes-chess-seq-02"]
    # --intrinsics describes the images as stored (no scaling)
    convert_dataset("sevenscenes", src / "chess" / "seq-01", tmp_path / "one", intrinsics="60 61 31.5 23.5")
    _, seqs = read_converted(tmp_path / "one")
    K = np.array([[60.0, 0, 31.5], [0, 61.0, 23.5], [0, 0, 1]])
    check_sequence(seqs["7scenes-chess-seq-01"], seq01, K, small, depth_step=1e-3)
    with pytest.raises(ConvertError, match="four numbers"):
        convert_dataset("sevenscenes", src, tmp_path / "bad", intrinsics="585 585 320")
    with pytest.raises(ConvertError, match="seq-09"):
        convert_dataset("sevenscenes", src, tmp_path / "none", sequences="seq-09")


def test_sevenscenes_bad_frames_are_counted(tmp_path):
    rng = np.random.default_rng(13)
    d = tmp_path / "7scenes" / "office" / "seq-01"
    bad = {1: "no_pose", 2: "nan_pose", 4: "short_pose", 5: "no_depth", 6: "no_color", 8: "all_invalid"}
    want = write_7scenes_seq(d, rng, 10, size=(32, 24), bad=bad)
    convert_dataset("sevenscenes", tmp_path / "7scenes", tmp_path / "out")
    manifest, seqs = read_converted(tmp_path / "out")
    # frames 0, 3, 7, 9 kept, renumbered 0..3, their timestamps still the frame numbers
    assert [w["timestamp"] for w in want] == [0.0, 3.0, 7.0, 9.0]
    check_sequence(seqs["7scenes-office-seq-01"], want, scaled_K(SEVEN_K, 0.05), (32, 24), depth_step=1e-3)
    entry = manifest["sequences"][0]
    # an all-65535 depth is empty: 65535 is read as invalid, not as 65.5 m
    counts = {"missing_pose": 1, "nonfinite_pose": 1, "unreadable_camera": 1, "missing_file": 2, "empty_depth": 1}
    assert entry["bad_frames"] == counts and manifest["bad_frame_counts"] == counts
    assert (entry["num_frames"], entry["source_frames"]) == (4, 10)
    assert dict(entry["bad_frame_examples"]) == {"frame-000001": "missing_pose", "frame-000002": "nonfinite_pose",
                                                 "frame-000004": "unreadable_camera", "frame-000005": "missing_file",
                                                 "frame-000006": "missing_file", "frame-000008": "empty_depth"}


# ---------------------------------------------------------------- Replica
@pytest.mark.slow
def test_replica_round_trip(tmp_path):
    rng = np.random.default_rng(21)
    src = tmp_path / "Replica"
    want = {"replica-room0": write_replica_scene(src / "room0", rng, 3),
            "replica-office0": write_replica_scene(src / "office0", rng, 4, first=2)}  # frames 2, 3 only
    (src / "cam_params.json").write_text("{}")  # in the release, not read
    convert_dataset("replica", src, tmp_path / "out")
    manifest, seqs = read_converted(tmp_path / "out")
    assert manifest["metric"] is True and manifest["bad_frame_counts"] == {}
    assert sorted(seqs) == sorted(want)
    for sid, frames in want.items():
        check_sequence(seqs[sid], frames, REPLICA_K, REPLICA_SIZE, depth_step=1 / 6553.5)
        assert all("depth.npy" in s for s, _ in seqs[sid])  # 1/6553.5 m steps kept as float metres
    # one scene folder as the root
    convert_dataset("replica", src / "office0", tmp_path / "office0")
    _, seqs = read_converted(tmp_path / "office0")
    check_sequence(seqs["replica-office0"], want["replica-office0"], REPLICA_K, REPLICA_SIZE, depth_step=1 / 6553.5)


def test_replica_intrinsics_default_scaled_and_option_through_the_cli(tmp_path):
    rng = np.random.default_rng(22)
    small = (60, 34)  # the 1200x680 aspect ratio: the default K is scaled by 0.05
    want = write_replica_scene(tmp_path / "Replica" / "room1", rng, 2, size=small)
    convert_dataset("replica", tmp_path / "Replica", tmp_path / "default")
    check_sequence(read_converted(tmp_path / "default")[1]["replica-room1"], want, scaled_K(REPLICA_K, 0.05), small,
                   depth_step=1 / 6553.5)
    rc = convert_main(["--dataset", "replica", "--root", str(tmp_path / "Replica"), "--out", str(tmp_path / "cli"),
                       "--intrinsics", "31 32 29.5 16.5", "--quiet"])
    assert rc == 0
    K = np.array([[31.0, 0, 29.5], [0, 32.0, 16.5], [0, 0, 1]])
    check_sequence(read_converted(tmp_path / "cli")[1]["replica-room1"], want, K, small, depth_step=1 / 6553.5)


def test_replica_bad_frames_and_bad_trajectories(tmp_path):
    rng = np.random.default_rng(23)
    src = tmp_path / "Replica"
    bad = {1: "nan_pose", 2: "no_color", 3: "no_depth", 5: "no_line"}
    want = write_replica_scene(src / "office1", rng, 6, size=(60, 34), bad=bad)
    # a line that is not 16 numbers: the line-to-frame numbering is lost, the scene is skipped
    write_replica_scene(src / "office2", rng, 2, size=(60, 34))
    traj = (src / "office2" / "traj.txt").read_text().splitlines()
    (src / "office2" / "traj.txt").write_text(traj[0] + "\n" + " ".join(traj[1].split()[:15]) + "\n")
    write_replica_scene(src / "office3", rng, 1, size=(60, 34))
    (src / "office3" / "traj.txt").unlink()
    convert_dataset("replica", src, tmp_path / "out")
    manifest, seqs = read_converted(tmp_path / "out")
    assert sorted(seqs) == ["replica-office1"]
    assert [w["timestamp"] for w in want] == [0.0, 4.0]
    check_sequence(seqs["replica-office1"], want, scaled_K(REPLICA_K, 0.05), (60, 34), depth_step=1 / 6553.5)
    entry = manifest["sequences"][0]
    counts = {"nonfinite_pose": 1, "missing_file": 2, "missing_pose": 1}
    assert entry["bad_frames"] == counts and manifest["bad_frame_counts"] == counts
    assert (entry["num_frames"], entry["source_frames"]) == (2, 6)
    reasons = {s["sequence_id"]: s["reason"] for s in manifest["skipped"]}
    assert "traj.txt: line 2: expected 16 numbers" in reasons["replica-office2"]
    assert "traj.txt: missing" in reasons["replica-office3"]
