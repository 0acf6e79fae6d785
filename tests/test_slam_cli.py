"""The SLAM CLI and its inputs/outputs: file naming and timestamps as published, piped input,
the four output files checked against the run's own result, and bad input ending in a
message and exit code 2 (never a traceback)."""
import io
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from _model_helpers import active_tiny
from slamformer.slam import InputError
from slamformer.slam.__main__ import main
from slamformer.slam.inputs import first_number, list_folder, stream_frames, video_frames
from slamformer.slam.outputs import confident_points, read_ply, read_tum, voxel_downsample


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """Our own checkpoint format: load_pretrained(path) finds the size in the file."""
    from slamformer.checkpoint import save_model
    return save_model(active_tiny(seed=1), tmp_path_factory.mktemp("ckpt") / "model.safetensors")


def test_cli_plain_state_dict_with_model_size(tmp_path):
    """A plain state dict (no size recorded) loads with model_size given."""
    write_frames(tmp_path / "in", ["f1.png", "f2.png"])
    ckpt = tmp_path / "tiny.pth"
    torch.save(active_tiny(seed=1).state_dict(), ckpt)
    assert main(["--checkpoint", str(ckpt), "--input", str(tmp_path / "in"), "--out", str(tmp_path / "o"), "--quiet",
                 "image_width=42", "model_size=tiny", "keyframe.mode=all"]) == 0


def write_frames(folder: Path, names, size=(30, 42), seed=0):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for n in names:
        cv2.imwrite(str(folder / n), rng.integers(0, 255, (*size, 3), dtype=np.uint8))


def test_file_name_timestamps():
    assert first_number("1305031102.175304.png") == pytest.approx(1305031102.175304)
    assert first_number("frame-000123.color.png") == 123.0
    assert first_number("frame000123.jpg") == 123.0
    assert first_number("image.png") is None


def test_folder_listing(tmp_path):
    write_frames(tmp_path / "seven", ["frame-000010.color.png", "frame-000002.color.png", "frame-000002.depth.png"])
    (tmp_path / "seven" / "frame-000002.pose.txt").write_text("1 0 0 0")
    got = list_folder(tmp_path / "seven")
    assert [(p.name, t) for p, t in got] == [("frame-000002.color.png", 2.0), ("frame-000010.color.png", 10.0)]
    write_frames(tmp_path / "tum" / "rgb", ["1305031102.275304.png", "1305031102.175304.png"])
    assert [t for _, t in list_folder(tmp_path / "tum")] == [1305031102.175304, 1305031102.275304]
    write_frames(tmp_path / "mixed", ["a.png", "frame1.png"])
    with pytest.raises(InputError, match="a.png: no number"):
        list_folder(tmp_path / "mixed")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty: no image files"):
        list_folder(tmp_path / "empty")


def test_piped_path_list(tmp_path):
    write_frames(tmp_path, ["x1.png", "x2.png"])
    text = f"# comment\n{tmp_path / 'x1.png'}\n5.5 {tmp_path / 'x2.png'}\n".encode()
    frames = list(stream_frames(io.BytesIO(text)))
    assert [f[1] for f in frames] == [0.0, 5.5]
    assert np.array_equal(frames[0][0], cv2.cvtColor(cv2.imread(str(tmp_path / "x1.png")), cv2.COLOR_BGR2RGB))
    with pytest.raises(InputError, match="line 1: .*nope.png: no such image"):
        list(stream_frames(io.BytesIO(b"nope.png\n")))


@pytest.mark.parametrize("ext,params", [(".png", []), (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90]),
                                        (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])])
def test_piped_encoded_images(ext, params):
    rng = np.random.default_rng(3)
    encoded = [cv2.imencode(ext, rng.integers(0, 255, (20, 28, 3), dtype=np.uint8), params)[1].tobytes() for _ in range(3)]
    frames = list(stream_frames(io.BytesIO(b"".join(encoded))))
    assert len(frames) == 3
    for (rgb, ts, _), data in zip(frames, encoded):
        ref = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert np.array_equal(rgb, ref)
    with pytest.raises(InputError, match="truncated"):
        list(stream_frames(io.BytesIO(b"".join(encoded)[:-30])))


def test_cli_outputs(tmp_path, checkpoint):
    write_frames(tmp_path / "in", [f"frame{i:06d}.jpg" for i in range(5)])
    out = tmp_path / "out"
    rc = main(["--checkpoint", str(checkpoint), "--input", str(tmp_path / "in"), "--out", str(out), "--quiet",
               "image_width=42", "keyframe.mode=all", "backend.every=2", "output.dense_npz=true",
               "output.conf_percentile=50"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 5 and summary["keyframes"] == 5 and summary["backend_passes"] == 3
    assert summary["config"]["backend"]["every"] == 2
    kf = np.load(out / "keyframes.npz")
    ts, T = read_tum(out / "trajectory.txt")
    assert list(ts) == [0, 1, 2, 3, 4] and list(kf["timestamps"]) == list(ts)
    np.testing.assert_allclose(T[:, :3, 3], kf["cam2world"][:, :3, 3], atol=1e-7)
    # rotations: the written quaternions give back the poses' rotations (up to the camera head's orthonormality)
    R = kf["cam2world"][:, :3, :3]
    np.testing.assert_allclose(T[:, :3, :3], R, atol=1e-5)
    pts, cols = read_ply(out / "points.ply")
    conf = kf["conf"].reshape(-1)
    assert len(pts) == summary["points_written"] == (conf >= np.percentile(conf, 50)).sum()
    ref_pts, ref_cols = confident_points(kf["points"], kf["conf"], kf["colors"], 50)
    np.testing.assert_allclose(pts, ref_pts, rtol=1e-6)
    assert np.array_equal(cols, ref_cols)
    preview = cv2.imread(str(out / "preview.png"))
    assert preview is not None and preview.std() > 0


def test_voxel_downsample_means():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.2, 0, 0]])
    cols = np.array([[0, 0, 0], [100, 200, 50], [9, 9, 9]], np.uint8)
    p, c = voxel_downsample(pts, cols, 0.1)
    order = np.argsort(p[:, 0])
    np.testing.assert_allclose(p[order], [[0.02, 0.02, 0.02], [0.2, 0, 0]], atol=1e-7)
    assert c[order].tolist() == [[50, 100, 25], [9, 9, 9]]


def test_cli_stdin_paths(tmp_path, checkpoint, monkeypatch):
    write_frames(tmp_path / "in", ["a1.png", "a2.png", "a3.png"])
    listing = "".join(f"{i * 0.5} {tmp_path / 'in' / n}\n" for i, n in enumerate(["a1.png", "a2.png", "a3.png"]))
    monkeypatch.setattr(sys, "stdin", type("S", (), {"buffer": io.BytesIO(listing.encode())})())
    rc = main(["--checkpoint", str(checkpoint), "--input", "-", "--out", str(tmp_path / "o"), "--quiet",
               "image_width=42", "keyframe.mode=all"])
    assert rc == 0
    assert list(read_tum(tmp_path / "o" / "trajectory.txt")[0]) == [0.0, 0.5, 1.0]


def bad_run(capsys, checkpoint, inp, out, *extra):
    rc = main(["--checkpoint", str(checkpoint), "--input", str(inp), "--out", str(out), "--quiet",
               "image_width=42", *extra])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert not Path(out).exists(), "nothing is written for a failed run"
    return rc, err


def test_cli_bad_inputs(tmp_path, checkpoint, capsys):
    out = tmp_path / "out"
    (tmp_path / "empty").mkdir()
    rc, err = bad_run(capsys, checkpoint, tmp_path / "empty", out)
    assert rc == 2 and "no image files" in err
    write_frames(tmp_path / "broken", ["f1.png", "f2.png"])
    (tmp_path / "broken" / "f2.png").write_bytes(b"not a png")
    rc, err = bad_run(capsys, checkpoint, tmp_path / "broken", out)
    assert rc == 2 and "f2.png: unreadable image" in err
    write_frames(tmp_path / "sizes", ["f1.png"])
    write_frames(tmp_path / "sizes", ["f2.png"], size=(32, 42))
    rc, err = bad_run(capsys, checkpoint, tmp_path / "sizes", out)
    assert rc == 2 and "f2.png" in err and "mixed image sizes" in err
    rc, err = bad_run(capsys, checkpoint, tmp_path / "missing", out)
    assert rc == 2 and "no such file or folder" in err
    rc, err = bad_run(capsys, checkpoint, tmp_path / "sizes", out, "pruning.schedule=cubic")
    assert rc == 2 and "pruning.schedule" in err
    rc, err = bad_run(capsys, checkpoint, tmp_path / "sizes", out, "nonsense.key=1")
    assert rc == 2 and "nonsense" in err
    (tmp_path / "afile").write_text("x")
    write_frames(tmp_path / "good", ["f1.png", "f2.png"])
    rc = main(["--checkpoint", str(checkpoint), "--input", str(tmp_path / "good"), "--out", str(tmp_path / "afile"),
               "--quiet", "image_width=42"])
    err = capsys.readouterr().err
    assert rc == 2 and "afile: exists and is not a folder" in err and "Traceback" not in err
    assert (tmp_path / "afile").read_text() == "x"


def test_no_motion_is_a_warning_naming_the_remedy(tmp_path, checkpoint, capsys):
    """A threshold above any motion: the keyframe test takes none after the first frame."""
    write_frames(tmp_path / "still", [f"f{i}.png" for i in range(4)])
    rc = main(["--checkpoint", str(checkpoint), "--input", str(tmp_path / "still"), "--out", str(tmp_path / "out"),
               "image_width=42", "keyframe.tau=1000"])
    assert rc == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["keyframes"] == 1
    warned = [ln for ln in capsys.readouterr().err.splitlines() if " W " in ln or "WARNING" in ln]
    assert any("gave 1 keyframe" in m and "keyframe.tau" in m and "keyframe.mode=all" in m for m in warned), warned


def test_cli_not_a_slamformer_checkpoint(tmp_path, capsys):
    write_frames(tmp_path / "in", ["f1.png", "f2.png"])
    bad = tmp_path / "other.pth"
    torch.save({"weight": torch.zeros(3)}, bad)
    rc, err = bad_run(capsys, bad, tmp_path / "in", tmp_path / "out")
    assert rc == 2 and "other.pth" in err
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"hello world, not a checkpoint")
    rc, err = bad_run(capsys, garbage, tmp_path / "in", tmp_path / "out")
    assert rc == 2 and "garbage.pth" in err


def test_video_with_one_frame(tmp_path, checkpoint, capsys):
    path = tmp_path / "one.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (42, 30))
    if not writer.isOpened():
        pytest.skip("opencv has no MJPG writer here")
    writer.write(np.zeros((30, 42, 3), np.uint8))
    writer.release()
    assert len(list(video_frames(path))) == 1
    rc, err = bad_run(capsys, checkpoint, path, tmp_path / "out")
    assert rc == 2 and "one.avi" in err and "at least 2" in err


def test_the_confidence_filter_keeps_the_top_share_at_its_default():
    """At the default 15 (the published PLY drops the lowest 15 %) the filter keeps the points
    whose confidence is at or above the 15th percentile: 85 of 100 distinct values, the lowest
    15 gone (at 50 a p <-> 100 - p mix-up cannot show), NaN points dropped."""
    rng = np.random.default_rng(0)
    conf = rng.permutation(np.arange(1.0, 101.0)).reshape(1, 10, 10)
    points = rng.normal(size=(1, 10, 10, 3))
    colors = rng.integers(0, 255, (1, 10, 10, 3), dtype=np.uint8)
    kept, kept_colors = confident_points(points, conf, colors, 15.0)
    threshold = np.percentile(np.arange(1.0, 101.0), 15)  # 15.85
    want = conf.reshape(-1) >= threshold
    assert want.sum() == 85 and len(kept) == 85
    np.testing.assert_array_equal(kept, points.reshape(-1, 3)[want])
    np.testing.assert_array_equal(kept_colors, colors.reshape(-1, 3)[want])
    points[0, 0, 0] = np.nan  # a non-finite point never reaches the PLY
    kept, _ = confident_points(points, conf, colors, 15.0)
    rest = conf.reshape(-1)[1:]  # the percentile over the finite points only
    assert np.isfinite(kept).all() and len(kept) == (rest >= np.percentile(rest, 15)).sum()
