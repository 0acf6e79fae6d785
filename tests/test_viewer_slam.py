"""The SLAM run's rerun recording (`viewer=rerun viewer.save=PATH`), read back with rerun's own
reader: its entities, one image per keyframe (the network input), the live log equal to the
frontend's view of each keyframe, and the final state equal to what the run wrote
(trajectory.txt, points.ply, keyframes.npz). User mistakes end in one line and exit 2; a run
without a viewer never imports rerun. Needs rerun-sdk (the `viz` extra); skips without it."""
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from _model_helpers import active_tiny
from slamformer.core.viewer import latest, pose_of, rerun_available
from slamformer.slam.__main__ import main
from slamformer.slam.outputs import read_ply, read_tum
from test_slam_cli import write_frames

REPO = Path(__file__).resolve().parents[1]
needs_rerun = pytest.mark.skipif(not rerun_available(), reason="rerun-sdk is not installed (the viz extra: "
                                                                 "pip install -e '.[viz]')")
N = 7


# the module-scoped recordings are made once, on one worker
pytestmark = pytest.mark.xdist_group("viewer_slam")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from slamformer.checkpoint import save_model
    return save_model(active_tiny(seed=1), tmp_path_factory.mktemp("ckpt") / "model.safetensors")


def write_smooth_frames(folder: Path, n: int, seed: int = 0):
    """Frames a JPEG keeps (smooth colour fields; noise would lose tens of grey levels)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        small = rng.integers(0, 255, (3, 4, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / f"frame{i:06d}.png"), cv2.resize(small, (42, 30), interpolation=cv2.INTER_LINEAR))


def decode_jpeg(row) -> np.ndarray:
    blob = row["EncodedImage:blob"][0]
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(bytes(blob), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def kf_rows(rows, k):
    return rows[f"/world/keyframes/kf_{k:06d}"]


@pytest.fixture(scope="module")
def run(tmp_path_factory, checkpoint):
    """One CLI run: 7 frames, every one a keyframe, backend after keyframes 3 and 6 and at the end."""
    if not rerun_available():
        pytest.skip("rerun-sdk is not installed (the viz extra: pip install -e '.[viz]')")
    from slamformer.core.viewer import read_recording
    tmp = tmp_path_factory.mktemp("slamrec")
    write_smooth_frames(tmp / "in", N)
    rrd = tmp / "rec" / "run.rrd"  # a folder that does not exist yet
    rc = main(["--checkpoint", str(checkpoint), "--input", str(tmp / "in"), "--out", str(tmp / "out"), "--quiet",
               "image_width=42", "keyframe.mode=all", "backend.every=3", "output.dense_npz=true",
               "output.conf_percentile=50", "viewer=rerun", f"viewer.save={rrd}"])
    assert rc == 0
    return tmp / "out", read_recording(rrd)


@needs_rerun
def test_recording_holds_every_entity_and_one_image_per_keyframe(run):
    out, rows = run
    kf = np.load(out / "keyframes.npz")
    expected = {"/world", "/world/camera", "/world/camera/image", "/world/camera/depth", "/world/trajectory", "/world/map",
                *(f"/world/keyframes/kf_{k:06d}{s}" for k in range(N) for s in ("", "/frustum", "/points"))}
    assert expected <= set(rows), sorted(expected - set(rows))
    assert rows["/world"][0]["ViewCoordinates:xyz"] == [[3, 2, 5]]  # RDF: right, down, forward (OpenCV)
    # 3D content under a Pinhole is in its image plane: rerun refuses to draw it in 3D
    pinholes = {e for e, rs in rows.items() if any("Pinhole:image_from_camera" in r for r in rs)}
    for e, rs in rows.items():
        if any("Points3D:positions" in r or "LineStrips3D:strips" in r for r in rs):
            assert not [p for p in pinholes if e.startswith(p + "/")], f"{e} is under a pinhole"
    images = rows["/world/camera/image"]
    assert len(images) == N == json.loads((out / "summary.json").read_text())["keyframes"]
    assert [r["frame"] for r in images] == list(kf["frame_indices"])
    for k, r in enumerate(images):  # each keyframe's own image (JPEG), in order
        img = decode_jpeg(r).astype(float)
        diffs = [np.abs(img - c.astype(float)).mean() for c in kf["colors"]]
        assert img.shape == kf["colors"][k].shape and np.argmin(diffs) == k and diffs[k] < 3, diffs
    depth = rows["/world/camera/depth"]
    assert len(depth) == N and all(d["DepthImage:format"][0]["width"] == 42 for d in depth)


@needs_rerun
def test_final_poses_trajectory_and_map_equal_the_written_files(run):
    out, rows = run
    ts, T = read_tum(out / "trajectory.txt")
    kf = np.load(out / "keyframes.npz")
    final = N  # the final state is logged one frame after the last
    for k in range(N):
        row = latest(kf_rows(rows, k))
        assert row["frame"] == final
        got = pose_of(row)
        np.testing.assert_allclose(got[:3, 3], T[k, :3, 3], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got[:3, :3], kf["cam2world"][k, :3, :3], atol=1e-6)  # the full 3x3, not a quaternion
        np.testing.assert_allclose(got[:3, :3], T[k, :3, :3], atol=1e-4)
        K = np.asarray(latest(rows[f"/world/keyframes/kf_{k:06d}/frustum"])["Pinhole:image_from_camera"][0]).reshape(3, 3).T
        np.testing.assert_allclose(K, kf["K"][k], rtol=1e-5)
        # the live points are cleared at the end: the map takes over
        assert "Clear:is_recursive" in latest(rows[f"/world/keyframes/kf_{k:06d}/points"])
    strip = np.asarray(latest(rows["/world/trajectory"])["LineStrips3D:strips"][0])
    np.testing.assert_allclose(strip, T[:, :3, 3], rtol=1e-5, atol=1e-6)
    pts, cols = read_ply(out / "points.ply")
    m = latest(rows["/world/map"])
    assert m["frame"] == final
    np.testing.assert_array_equal(np.asarray(m["Points3D:positions"], np.float32), pts)
    rgb = np.asarray(m["Points3D:colors"], np.uint32)  # packed 0xRRGGBBAA
    np.testing.assert_array_equal(np.stack([rgb >> 24, (rgb >> 16) & 255, (rgb >> 8) & 255], 1), cols)


@needs_rerun
def test_live_log_is_the_frontend_view_and_the_backend_refines_it(tmp_path, checkpoint):
    """The Python API with the viewer from the config: each keyframe's first logged pose and
    depth are the heads on its frontend map tokens (result.frontend), the cloud grows one
    keyframe at a time, and every backend pass re-logs the poses."""
    from slamformer.core.viewer import read_recording
    from slamformer.slam import SLAM, SLAMConfig
    cfg = SLAMConfig(image_width=42)
    cfg.keyframe.mode, cfg.backend.every, cfg.output.frontend_outputs = "all", 3, True
    cfg.viewer.kind, cfg.viewer.save, cfg.viewer.points_per_keyframe = "rerun", str(tmp_path / "api.rrd"), 100
    slam = SLAM(active_tiny(seed=1), cfg)
    rng = np.random.default_rng(5)
    for i in range(N):
        slam.add_frame(rng.integers(0, 255, (30, 42, 3), dtype=np.uint8), float(i))
    result = slam.finish()  # the SLAM opened the viewer, so it closes it: the file is complete
    rows = read_recording(tmp_path / "api.rrd")
    fe = result.frontend
    for k in range(N):
        first = kf_rows(rows, k)[0]
        assert first["frame"] == k
        np.testing.assert_allclose(pose_of(first), fe["cam2world"][k], rtol=1e-4, atol=1e-5)
        pts = rows[f"/world/keyframes/kf_{k:06d}/points"][0]["Points3D:positions"]
        assert len(pts) == 100  # points_per_keyframe of its 30 x 42 (at least half confident)
    for k, d in enumerate(rows["/world/camera/depth"]):
        buf = np.frombuffer(bytes(d["DepthImage:buffer"][0]), np.float16).reshape(result.image_size)
        np.testing.assert_allclose(buf, fe["local_points"][k][..., 2], rtol=2e-3)
    # the growing trajectory: one more keyframe each time (from the second on), and the same
    # length again after each backend pass (after keyframes 3, 6 and at the end, 7)
    lengths = [len(r["LineStrips3D:strips"][0]) for r in rows["/world/trajectory"] if r["frame"] < N]
    assert lengths == [2, 3, 3, 4, 5, 6, 6, 7, 7]
    # a backend pass after keyframe 3 (frame 2) re-logs keyframes 0-2 at that time
    assert [r["frame"] for r in kf_rows(rows, 0)] == [0, 2, 5, 6, N]
    assert result.stats["viewer_seconds"] > 0


@needs_rerun
def test_viewer_mistakes_are_one_line_and_exit_2(tmp_path, checkpoint, capsys, monkeypatch):
    write_frames(tmp_path / "in", ["f1.png", "f2.png"])

    def bad(*extra):
        rc = main(["--checkpoint", str(checkpoint), "--input", str(tmp_path / "in"), "--out", str(tmp_path / "out"),
                   "--quiet", "image_width=42", *extra])
        err = capsys.readouterr().err
        assert rc == 2 and "Traceback" not in err and not (tmp_path / "out").exists(), err
        lines = err.strip().splitlines()
        assert len(lines) == 1, lines
        return lines[0]

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    line = bad("viewer=rerun")  # headless, nothing to save to: says what to do
    assert "no display" in line and "viewer.save=" in line and "viewer.live=serve" in line
    assert "viewer.live=spawn" in bad("viewer=rerun", "viewer.live=spawn")
    assert ".rrd" in bad("viewer=rerun", f"viewer.save={tmp_path / 'run.txt'}")
    (tmp_path / "adir.rrd").mkdir()
    assert "is a folder" in bad("viewer=rerun", f"viewer.save={tmp_path / 'adir.rrd'}")
    assert "add viewer=rerun" in bad(f"viewer.save={tmp_path / 'x.rrd'}")
    assert "viewer.live" in bad("viewer=rerun", "viewer.live=window")
    import socket
    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    line = bad("viewer=rerun", "viewer.live=connect", f"viewer.url=rerun+http://127.0.0.1:{port}/proxy")
    assert "no viewer listens" in line and str(port) in line
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    line = bad("viewer=rerun", f"viewer.save={tmp_path / 'x.rrd'}")
    assert "rerun-sdk" in line and ".[viz]" in line


def test_no_viewer_never_imports_rerun(tmp_path, checkpoint):
    write_frames(tmp_path / "in", ["f1.png", "f2.png"])
    code = ("import sys; from slamformer.slam.__main__ import main; "
            f"rc = main(['--checkpoint', {str(checkpoint)!r}, '--input', {str(tmp_path / 'in')!r}, '--out', "
            f"{str(tmp_path / 'out')!r}, '--quiet', 'image_width=42', 'keyframe.mode=all']); "
            "assert rc == 0; assert 'rerun' not in sys.modules, 'rerun imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=300)
