"""Converter inputs a user really has: text files in other encodings, 8-bit depth PNGs, images of
another size than their intrinsics, temporary files a kill -9 left, and the command line
(`--config FILE.yaml` with key=value overrides, errors without tracebacks)."""
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from convert_fixtures import H, W, check_round_trip, random_K, random_pose
from test_convert_generic import build_folder, build_tum
from test_convert_layouts import build_hm3d
from training.data.convert import convert_dataset

REPO = Path(__file__).resolve().parents[1]


def _skip_reason(manifest: dict, sequence_id: str) -> str:
    return [s for s in manifest["skipped"] if s["sequence_id"] == sequence_id][0]["reason"]


def test_non_utf8_text_skips_only_that_sequence(tmp_path):
    exp = build_folder(tmp_path / "src", np.random.default_rng(50))
    poses = tmp_path / "src" / "a" / "poses.txt"
    poses.write_bytes(poses.read_text().encode("utf-16"))
    m = convert_dataset("folder", tmp_path / "src", tmp_path / "out")
    assert str(poses) in _skip_reason(m, "folder-a") and "UTF-8" in _skip_reason(m, "folder-a")
    del exp.sequences["folder-a"], exp.bad["folder-a"]
    exp.skipped = ["folder-a"]
    check_round_trip(tmp_path / "out", exp)

    build_tum(tmp_path / "tum", np.random.default_rng(51))
    gt = tmp_path / "tum" / "rgbd_dataset_freiburg1_xyz" / "groundtruth.txt"
    gt.write_bytes(np.random.default_rng(0).integers(0, 256, 400, dtype=np.uint8).tobytes())  # binary
    m = convert_dataset("tum", tmp_path / "tum", tmp_path / "tum_out")
    assert str(gt) in _skip_reason(m, "tum-rgbd_dataset_freiburg1_xyz")
    assert [s["id"] for s in m["sequences"]] == ["tum-rgbd_dataset_freiburg3_office"]


def test_bom_and_crlf_read_like_plain_text(tmp_path):
    exp = build_folder(tmp_path / "src", np.random.default_rng(52))
    for seq in ("a", "b"):
        for name in ("poses.txt", "intrinsics.txt"):
            path = tmp_path / "src" / seq / name
            path.write_bytes(b"\xef\xbb\xbf" + path.read_text().replace("\n", "\r\n").encode())
    convert_dataset("folder", tmp_path / "src", tmp_path / "out")
    check_round_trip(tmp_path / "out", exp)
    tum = build_tum(tmp_path / "tum", np.random.default_rng(53))
    for d in (tmp_path / "tum").iterdir():
        for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
            (d / name).write_bytes(b"\xef\xbb\xbf" + (d / name).read_text().replace("\n", "\r\n").encode())
    convert_dataset("tum", tmp_path / "tum", tmp_path / "tum_out")
    check_round_trip(tmp_path / "tum_out", tum)


def test_8bit_depth_png_is_a_bad_frame_of_its_own(tmp_path):
    exp = build_folder(tmp_path / "src", np.random.default_rng(54))
    depth = tmp_path / "src" / "a" / "depth" / "2.png"
    cv2.imwrite(str(depth), np.full((H, W), 200, np.uint8))  # looks like 200 mm if read as a number
    m = convert_dataset("folder", tmp_path / "src", tmp_path / "out")
    entry = {s["id"]: s for s in m["sequences"]}["folder-a"]
    assert entry["bad_frames"] == {"missing_file": 1, "depth_8bit": 1}
    assert ["2", "depth_8bit"] in entry["bad_frame_examples"]
    exp.sequences["folder-a"] = [f for f in exp.sequences["folder-a"] if f["name"] != "2"]
    exp.bad["folder-a"] = {"missing_file": 1, "depth_8bit": 1}
    check_round_trip(tmp_path / "out", exp)


def _save_cam(path: Path, intrinsics, T) -> None:
    np.savez(path, intrinsics=np.asarray(intrinsics, float), cam2world=T)


def test_intrinsics_of_another_image_size_are_scaled_or_refused(tmp_path):
    exp = build_hm3d(tmp_path / "src", np.random.default_rng(55))
    d = tmp_path / "src" / "00009-vLpv2VX547B"
    rng = np.random.default_rng(56)
    # frame 1: K published for a 2x larger image of the same aspect: scaled to the 16x12 rgb
    K, T = random_K(rng), random_pose(rng)
    big = np.array([[2 * K[0, 0], 0, 2 * K[0, 2] + 0.5], [0, 2 * K[1, 1], 2 * K[1, 2] + 0.5], [0, 0, 1]])
    _save_cam(d / "1.npz", [2 * W, 2 * H, big[0, 0], big[1, 1], big[0, 2], big[1, 2]], T)
    # frame 2: K for a 20x12 image (another aspect ratio: a crop): refused
    _save_cam(d / "2.npz", [20, 12, K[0, 0], K[1, 1], 9.5, K[1, 2]], T)
    # frame 3: no size, but a principal point that belongs to a 2x larger image: refused
    _save_cam(d / "3.npz", big, T)
    m = convert_dataset("hm3d_authors", tmp_path / "src", tmp_path / "out")
    entry = {s["id"]: s for s in m["sequences"]}["hm3d_authors-00009-vLpv2VX547B"]
    assert entry["bad_frames"] == {"intrinsics_size": 2}
    frames = [f for f in exp.sequences["hm3d_authors-00009-vLpv2VX547B"] if f["name"] not in ("2", "3")]
    frames[0] = dict(frames[0], K=K, cam2world=T)  # frame "1": (c + 0.5) * 2 - 0.5 scaled back to c
    exp.sequences["hm3d_authors-00009-vLpv2VX547B"] = frames
    exp.bad["hm3d_authors-00009-vLpv2VX547B"] = {"intrinsics_size": 2}
    check_round_trip(tmp_path / "out", exp)


def test_rerun_removes_temporaries_a_killed_run_left(tmp_path):
    build_folder(tmp_path / "src", np.random.default_rng(57))
    out = tmp_path / "out"
    convert_dataset("folder", tmp_path / "src", out)
    left = [out / "shards" / ".train-000000.tar.k9x2.tmp", out / "convert" / ".train-000000.json.a1b2.tmp",
            out / ".manifest.json.zz.tmp"]
    for p in left:
        p.write_bytes(b"partial")
    other_split = out / "shards" / ".val-000000.tar.q.tmp"  # another split's run may be writing it
    other_split.write_bytes(b"partial")
    convert_dataset("folder", tmp_path / "src", out)
    assert not any(p.exists() for p in left) and other_split.exists()


# ---------------------------------------------------------------- the command line
def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "training.data.convert", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_config_file_and_overrides(tmp_path):
    exp = build_tum(tmp_path / "src", np.random.default_rng(58))
    cfg = tmp_path / "tum.yaml"
    cfg.write_text(f"dataset: tum\nroot: {tmp_path / 'src'}\nout: {tmp_path / 'nowhere'}\nmax_dt: 0.5\n"
                   "shard_size_mb: 0.000001\n")
    # an override changes the YAML's value, a flag wins over both
    r = _cli("--config", cfg, f"out={tmp_path / 'out'}", "max_dt=0.02", "--workers", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    check_round_trip(tmp_path / "out", exp)
    import json

    opts = json.loads((tmp_path / "out" / "convert_options.json").read_text())
    assert (opts["max_dt"], opts["workers"], opts["shard_size_mb"]) == (0.02, 2, 1e-6)
    assert not (tmp_path / "nowhere").exists()
    for args, message in (([f"max_dtt=0.1"], "unknown key 'max_dtt'"), (["workers=two"], "'workers'"),
                          (["dataset=kitti"], "'dataset'")):
        r = _cli("--config", cfg, *args)
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


@pytest.mark.slow
def test_user_mistakes_end_without_a_traceback(tmp_path):
    build_folder(tmp_path / "src", np.random.default_rng(59))
    afile = tmp_path / "a_file"
    afile.write_text("x")
    for out in (afile, afile / "sub"):
        r = _cli("--dataset", "folder", "--root", tmp_path / "src", "--out", out)
        assert r.returncode == 2 and str(afile) in r.stderr and "Traceback" not in r.stderr, r.stderr
    unwritable = Path("/sys/kernel/slamformer_test_out")  # refused even to root (tests here run as root)
    if Path("/sys/kernel").is_dir():
        r = _cli("--dataset", "folder", "--root", tmp_path / "src", "--out", unwritable)
        assert r.returncode == 2 and str(unwritable) in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = _cli("--dataset", "folder", "--root", tmp_path / "missing", "--out", tmp_path / "o")
    assert r.returncode == 2 and str(tmp_path / "missing") in r.stderr and "Traceback" not in r.stderr
    r = _cli("--dataset", "folder", "--out", tmp_path / "o")
    assert r.returncode == 2 and "root" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_ctrl_c_says_interrupted_and_exits_130(tmp_path):
    """SIGINT while converting (a layout whose frame loading is slowed down by a wrapper)."""
    import os
    import signal
    import time

    build_folder(tmp_path / "src", np.random.default_rng(60))
    script = ("import sys, time\n"
              "from training.data.convert.base import Converter\n"
              "real = Converter.load_frame\n"
              "def slow(self, ref, i):\n"
              "    print('frame', flush=True); time.sleep(0.5); return real(self, ref, i)\n"
              "Converter.load_frame = slow\n"
              "from training.data.convert.__main__ import main\n"
              "sys.exit(main(sys.argv[1:]))\n")
    proc = subprocess.Popen([sys.executable, "-c", script, "--dataset", "folder", "--root", str(tmp_path / "src"),
                             "--out", str(tmp_path / "out")], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    assert proc.stdout.readline().strip() == "frame"
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err and "rerun" in err and "Traceback" not in err, err
    time.sleep(0.1)
    assert not list((tmp_path / "out" / "shards").glob("*.tar"))  # nothing half-written is visible
