"""`python -m datagen inspect DATASET --viewer / --save PATH.rrd` on a tiny generated dataset, read
back with rerun's reader and held against the dataset's own data: the scene's .glb byte for
byte (also when it is not cached and is rebuilt from its seed), every frame's pose, planned
pose, stored RGB bytes and depth, the dense planned path. The dataset is only read. User
mistakes end in one line and exit 2. Needs rerun-sdk (the `viz` extra); skips without it."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("embreex")

from datagen.shards import SHARD_DIR, decode_sample, iter_shard, read_manifest  # noqa: E402
from slamformer.core.viewer import latest, pose_of, rerun_available  # noqa: E402
from test_dataset_readonly import _generate  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1",
       "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)}
needs_rerun = pytest.mark.skipif(not rerun_available(), reason="rerun-sdk is not installed (the viz extra: "
                                                                 "pip install -e '.[viz]')")


def _datagen(*args, env=ENV):
    return subprocess.run([sys.executable, "-m", "datagen", *map(str, args)], env=env, cwd=REPO, capture_output=True,
                          text=True, timeout=300)


# the module-scoped recordings are made once, on one worker
pytestmark = pytest.mark.xdist_group("viewer_datagen")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    if not rerun_available():
        pytest.skip("rerun-sdk is not installed (the viz extra: pip install -e '.[viz]')")
    out = tmp_path_factory.mktemp("dgview") / "ds"
    subprocess.run(_generate(out), check=True, env=ENV, cwd=REPO, timeout=300, capture_output=True)
    return out


def _state(folder: Path) -> dict:
    return {p.relative_to(folder): p.stat().st_mtime_ns for p in sorted(folder.rglob("*"))}


@needs_rerun
def test_recording_holds_the_dataset(dataset, tmp_path):
    from slamformer.core.viewer import read_recording
    before = _state(dataset)
    rrd = tmp_path / "ds.rrd"
    r = _datagen("inspect", dataset, "--save", rrd)
    assert r.returncode == 0, r.stderr
    assert _state(dataset) == before, "the viewer writes nothing into the dataset"
    rows = read_recording(rrd)
    (seq,) = read_manifest(dataset)["sequences"]
    scene, sid = seq["scene_id"], seq["id"]
    base = f"/scenes/{scene}/{sid}"
    assert {f"/scenes/{scene}", f"/scenes/{scene}/mesh", f"{base}/planned_path", f"{base}/perturbed_path",
            f"{base}/start_goal", f"{base}/camera", f"{base}/camera/image", f"{base}/camera/depth",
            f"{base}/planned_camera"} <= set(rows), sorted(rows)
    # the mesh: the cached scene's .glb, as it is
    mesh = rows[f"/scenes/{scene}/mesh"][0]
    glb = dataset / "scenes" / scene / f"{scene}.glb"
    assert bytes(mesh["Asset3D:blob"][0]) == glb.read_bytes()
    raws = [raw for raw in iter_shard(dataset / SHARD_DIR / seq["shard"])]
    frames = [decode_sample(raw) for raw in raws]
    n = seq["num_frames"]
    assert len(frames) == n and len(rows[f"{base}/camera"]) == n and len(rows[f"{base}/camera/image"]) == n
    for fr, raw, cam, planned, img, dep in zip(frames, raws, rows[f"{base}/camera"], rows[f"{base}/planned_camera"],
                                                rows[f"{base}/camera/image"], rows[f"{base}/camera/depth"]):
        assert cam["frame"] == planned["frame"] == img["frame"] == dep["frame"] == fr.frame_index
        np.testing.assert_allclose(pose_of(cam), fr.cam2world, atol=2e-6)  # the perturbed pose the frame was rendered at
        np.testing.assert_allclose(pose_of(planned), np.asarray(fr.info["planned_cam2world"]), atol=2e-6)
        assert not np.allclose(pose_of(cam), pose_of(planned), atol=1e-3)  # the two differ by the perturbation
        np.testing.assert_allclose(np.asarray(cam["Pinhole:image_from_camera"][0]).reshape(3, 3).T, fr.K, rtol=1e-6)
        assert bytes(img["EncodedImage:blob"][0]) == raw["rgb.png"]  # the stored bytes, not a re-encoding
        fmt = dep["DepthImage:format"][0]
        mm = np.frombuffer(bytes(dep["DepthImage:buffer"][0]), np.uint16).reshape(fmt["height"], fmt["width"])
        assert dep["DepthImage:meter"] == [1000.0]
        np.testing.assert_allclose(mm / 1000.0, fr.depth_m, atol=5e-4)
    with np.load(dataset / seq["trajectory"]) as z:
        planned_path = z["planned_cam2world"][:, :3, 3]
    np.testing.assert_allclose(np.asarray(rows[f"{base}/planned_path"][0]["LineStrips3D:strips"][0]), planned_path,
                               atol=2e-6)
    np.testing.assert_allclose(np.asarray(rows[f"{base}/perturbed_path"][0]["LineStrips3D:strips"][0]),
                               [f.cam2world[:3, 3] for f in frames], atol=2e-6)
    np.testing.assert_allclose(np.asarray(latest(rows[f"{base}/start_goal"])["Points3D:positions"]),
                               [seq["start"], seq["goal"]], atol=2e-6)


@needs_rerun
def test_procedural_mesh_is_rebuilt_when_not_cached_and_torch_stays_out(dataset, tmp_path):
    from slamformer.core.viewer import read_recording
    copy = tmp_path / "nocache"
    shutil.copytree(dataset, copy, ignore=shutil.ignore_patterns("scenes", "inspect"))
    rrd = tmp_path / "rebuilt.rrd"
    code = ("import logging, sys; logging.basicConfig(level=logging.INFO); from datagen.viewer import show_dataset; "
            f"show_dataset({str(copy)!r}, save={str(rrd)!r}, live='off'); "
            "assert 'torch' not in sys.modules, 'datagen imported torch'")
    r = subprocess.run([sys.executable, "-c", code], env=ENV, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "rebuilt from preset 'apartment' seed 0" in r.stderr
    (seq,) = read_manifest(copy)["sequences"]
    mesh = read_recording(rrd)[f"/scenes/{seq['scene_id']}/mesh"][0]
    glb = dataset / "scenes" / seq["scene_id"] / f"{seq['scene_id']}.glb"
    assert bytes(mesh["Asset3D:blob"][0]) == glb.read_bytes()  # the generator is deterministic


@needs_rerun
def test_viewer_mistakes_are_one_line_and_exit_2(dataset, tmp_path):
    headless = {k: v for k, v in ENV.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}

    def one_line(r):
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and "Traceback" not in r.stderr and lines[-1].startswith("error: "), r.stderr
        return lines[-1]

    line = one_line(_datagen("inspect", dataset, "--viewer", env=headless))
    assert "no display" in line and "--save run.rrd" in line and "--viewer serve" in line
    assert ".rrd" in one_line(_datagen("inspect", dataset, "--save", tmp_path / "x.png"))
    line = one_line(_datagen("inspect", dataset, "--save", tmp_path / "x.rrd", "--sequence", "nope"))
    assert "nope" in line and read_manifest(dataset)["sequences"][0]["id"] in line
    assert "manifest" in one_line(_datagen("inspect", tmp_path / "missing", "--save", tmp_path / "y.rrd"))
    code = ("import sys; sys.modules['rerun'] = None; from datagen.cli import main; "  # as if rerun-sdk were absent
            f"sys.exit(main(['inspect', {str(dataset)!r}, '--save', {str(tmp_path / 'z.rrd')!r}]))")
    r = subprocess.run([sys.executable, "-c", code], env=ENV, cwd=REPO, capture_output=True, text=True, timeout=300)
    line = one_line(r)
    assert "rerun-sdk" in line and ".[viz]" in line
