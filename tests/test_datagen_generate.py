"""End to end: `python -m datagen generate` on real procedural scenes with the builtin simulator
(tiny resolution), checked against independent computation: geodesics and regions re-queried,
camera clearance against the mesh by exact closest-point search, perturbations recomputed from
the stored poses, frames re-rendered and compared with what plain webdataset reads back,
resume after SIGKILL and worker-count independence compared byte for byte; what a rerun,
merge or validate does with a damaged, moved or foreign folder."""
from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("embreex")

from datagen.config import DatagenConfig  # noqa: E402
from datagen.generate import generate, intrinsics  # noqa: E402
from datagen.shards import SHARD_DIR, decode_sample, iter_shard, read_manifest, shard_paths  # noqa: E402
from datagen.sources import load_description  # noqa: E402
from slamformer.core.config import load_config  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "datagen" / "procedural.yaml"
# small but real: two multi-room scenes (one with two floors), >= 10 m start-goal geodesic
TINY = [
    "scenes.count=2", "scenes.presets=[apartment,multi-floor]", "trajectories_per_scene=1",
    "render.width=64", "render.height=48", "render.rgb_format=png", "render.depth_format=npy",
    "trajectory.step_m=0.05", "trajectory.keyframe_translation_m=0.25", "trajectory.keyframe_rotation_deg=20",
    "trajectory.look_around_every_m=5", "start_goal.max_geodesic_m=12", "start_goal.candidates=200",
]
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def _cfg(out: Path, extra=()) -> DatagenConfig:
    return load_config(DatagenConfig, CONFIG, [f"out={out}", *TINY, *extra])


def _cli(out: Path, *args, extra=()):
    return [sys.executable, "-m", "datagen", "generate", "--config", str(CONFIG), f"out={out}", *TINY, *extra,
            *args]


def _dataset_bytes(out: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted((out / SHARD_DIR).glob("*.tar"))}


def _sequences(out: Path) -> list:
    return read_manifest(out)["sequences"]


# Every test here runs the generator or reads what it generated (slow). The module-scoped dataset
# is built once: the file's tests stay on one xdist worker (`make test`).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("datagen_generate")]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dg") / "ref"
    subprocess.run(_cli(out), check=True, env=ENV, cwd=REPO, timeout=300)
    return out


@pytest.fixture(scope="module")
def sims(dataset):
    from datagen.sim import open_scene

    cfg = _cfg(dataset)
    opened = {}
    for folder in sorted((dataset / "scenes").iterdir()):
        desc = load_description(folder)
        opened[desc.scene_id] = open_scene(desc, agent_radius=cfg.sim.agent_radius)
    yield opened
    for s in opened.values():
        s.close()


def _frames(out: Path, seq: dict):
    return [decode_sample(s) for s in iter_shard(out / SHARD_DIR / seq["shard"])]


# every field the generator writes into a sequence entry; each is recomputed below
SEQUENCE_FIELDS = {"id", "index", "scene_id", "shard", "num_frames", "path_length_m", "start_goal_geodesic_m", "floors",
                   "regions", "category", "width", "height", "K", "trajectory", "start", "goal", "start_region",
                   "goal_region"}
PERTURB_FIELDS = {"rejections", "dropped_keyframes"}  # counts by reason (datagen.perturb), checked where written


def test_every_manifest_field_against_recomputation(dataset, sims):
    """Each manifest field recomputed from something other than the generator's bookkeeping:
    the shard's own samples, the trajectory file, the scene's semantic files and rooms sidecar,
    the simulator's geodesic, the pinhole formula, the config."""
    from datagen import __version__
    from datagen.generate import hashed_config
    from datagen.scenes.procedural import load_rooms
    from datagen.scenes.semantic import RegionLookup
    from slamformer.core.config import config_hash, config_to_dict

    m = read_manifest(dataset)
    cfg = _cfg(dataset)
    expected_hash = config_hash({k: v for k, v in config_to_dict(cfg).items() if k != "out"}
                                | {"scenes": {k: v for k, v in config_to_dict(cfg)["scenes"].items() if k != "cache_dir"}})
    assert expected_hash == config_hash(hashed_config(cfg))
    top = {k: v for k, v in m.items() if k not in ("sequences", "written_at")}
    assert top == {
        "format_version": 2, "generator": {"name": "datagen", "version": __version__}, "config": config_to_dict(cfg),
        "config_hash": expected_hash, "seed": cfg.seed, "split": "train",
        "source": {"backend": "builtin", "scenes": "procedural", "root": None, "scene_split": None,
                   "presets": ["apartment", "multi-floor"], "metric": True},
        "metric": True, "skipped": [], "errors": [], "planned_sequences": 2, "complete": True,
        "totals": {"sequences": 2, "frames": sum(s["num_frames"] for s in m["sequences"]), "shards": 2},
        "shard_digests": {name: {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
                          for name, data in _dataset_bytes(dataset).items()}}
    f = 32.0 / np.tan(np.radians(cfg.render.hfov_deg) / 2)  # (W / 2) / tan(hfov / 2)
    K = [[f, 0.0, 31.5], [0.0, f, 23.5], [0.0, 0.0, 1.0]]
    for index, (s, preset) in enumerate(zip(m["sequences"], ["apartment", "multi-floor"])):
        assert set(s) - PERTURB_FIELDS == SEQUENCE_FIELDS, set(s) ^ SEQUENCE_FIELDS
        scene = f"proc-{preset}-{index}"  # scene i: preset i % 2, seed scenes.seed + i
        assert (s["id"], s["index"], s["scene_id"], s["shard"]) == (f"{scene}_000", index, scene, f"train-{index:06d}.tar")
        assert s["trajectory"] == f"trajectories/{scene}_000.npz"
        frames = _frames(dataset, s)
        assert s["num_frames"] == len(frames) >= 30
        rec = json.loads((dataset / SHARD_DIR / f"train-{index:06d}.json").read_text())
        if "dropped_keyframes" in s:  # by reason: together, the planned keyframes that are not stored
            assert sum(s["dropped_keyframes"].values()) == rec["stats"]["keyframes_planned"] - len(frames)
        if "rejections" in s:
            assert all(isinstance(n, int) and n > 0 for n in s["rejections"].values())
        assert all(fr.rgb.shape == (48, 64, 3) for fr in frames) and (s["width"], s["height"]) == (64, 48)
        np.testing.assert_allclose(s["K"], K, rtol=1e-12)
        assert all(np.array_equal(fr.K, s["K"]) for fr in frames)
        sim = sims[scene]
        rooms = load_rooms(sim.scene)
        assert s["category"] == rooms["preset"] == preset
        lookup = RegionLookup.from_scene(sim.scene)
        with np.load(dataset / s["trajectory"]) as z:
            path, kept, floor_pts = z["path"], z["keyframe_indices"], z["floor_points"]
            assert np.array_equal(s["start"], z["start"]) and np.array_equal(s["goal"], z["goal"])
            dense = z["planned_cam2world"]
        assert [fr.info["dense_index"] for fr in frames] == kept.tolist()
        # the length the camera walks: its dense floor points (look-arounds add none; the
        # resampling at tau-sized steps cuts corners by well under 2 %)
        walked = np.linalg.norm(np.diff(floor_pts, axis=0), axis=1).sum()
        assert abs(walked - s["path_length_m"]) < 0.02 * s["path_length_m"], (walked, s["path_length_m"])
        assert all(np.allclose(fr.info["planned_cam2world"], dense[k]) for fr, k in zip(frames, kept))
        assert abs(sim.geodesic_distance(np.array(s["start"]), np.array(s["goal"])) - s["start_goal_geodesic_m"]) < 1e-6
        assert s["start_region"] == lookup.region_of(s["start"]) >= 0
        assert s["goal_region"] == lookup.region_of(s["goal"]) >= 0
        visited = lookup.regions_of(floor_pts[kept])
        assert s["regions"] == sorted(set(visited.tolist()) - {-1}) and len(s["regions"]) >= 2
        # floors: the sidecar's floor level nearest to each keyframe's floor point
        levels = np.array([fl["y"] for fl in rooms["floors"]])
        nearest = np.abs(floor_pts[kept][:, 1:2] - levels[None]).argmin(axis=1)
        assert s["floors"] == sorted(set(nearest.tolist()))
    assert {p.name for p in shard_paths(dataset)} == {"train-000000.tar", "train-000001.tar"}


def test_start_goal_geodesic_and_regions(dataset, sims):
    from datagen.scenes.semantic import RegionLookup

    for s in _sequences(dataset):
        sim = sims[s["scene_id"]]
        start, goal = np.array(s["start"]), np.array(s["goal"])
        d = sim.geodesic_distance(start, goal)
        assert d >= 10.0 and abs(d - s["start_goal_geodesic_m"]) < 1e-6
        # regions from the semantic files directly, not through the simulator
        lookup = RegionLookup.from_scene(sim.scene)
        r0, r1 = lookup.region_of(start), lookup.region_of(goal)
        assert r0 >= 0 and r1 >= 0 and r0 != r1
        # the planned path really is that long
        with np.load(dataset / s["trajectory"]) as z:
            assert abs(np.linalg.norm(np.diff(z["path"], axis=0), axis=1).sum() - d) < 1e-6
            assert abs(z["arclength"][-1] - s["path_length_m"]) < 1e-6


def test_keyframes_navigable_height_and_collision_free(dataset, sims):
    import trimesh

    cfg = _cfg(dataset)
    for s in _sequences(dataset):
        sim = sims[s["scene_id"]]
        mesh = sim.mesh.to_trimesh()
        frames = _frames(dataset, s)
        planned = np.array([f.info["planned_cam2world"] for f in frames])
        actual = np.array([f.cam2world for f in frames])
        # planned camera: over navigable floor, at the configured height (smooth jitter, stairs)
        for T in planned:
            p = T[:3, 3]
            floor_y = sim.floor_height(p - [0, cfg.trajectory.camera_height_m, 0])
            assert sim.is_navigable(np.array([p[0], floor_y, p[2]]))
            assert abs(p[1] - floor_y - cfg.trajectory.camera_height_m) < 4 * cfg.trajectory.height_jitter_m + 0.2
        # stored (perturbed) camera centre: at least min_clearance from every triangle (exact)
        _, dist, _ = trimesh.proximity.closest_point(mesh, actual[:, :3, 3])
        assert dist.min() >= cfg.perturb.min_clearance_m - 1e-6, dist.min()
        # and inside the building: the scene's floor is below and its ceiling above the camera
        down = mesh.ray.intersects_any(actual[:, :3, 3], np.tile([0, -1, 0], (len(actual), 1)))
        up = mesh.ray.intersects_any(actual[:, :3, 3], np.tile([0, 1, 0], (len(actual), 1)))
        assert down.all() and up.all()
        valid = np.array([(f.depth_m > 0).mean() for f in frames])
        assert valid.min() >= cfg.perturb.min_valid_depth_fraction


def test_perturbation_statistics_match_config(dataset):
    from scipy.spatial.transform import Rotation

    cfg = _cfg(dataset)
    ang, tr = [], []
    for s in _sequences(dataset):
        for f in _frames(dataset, s):
            P, T = np.array(f.info["planned_cam2world"]), f.cam2world
            # recompute the perturbation from the two stored poses (scipy, camera-frame YXZ)
            e = Rotation.from_matrix(P[:3, :3].T @ T[:3, :3]).as_euler("YXZ", degrees=True)
            a = np.array([-e[0], e[1], e[2]])
            rec = f.info["perturbation"]
            assert np.allclose(a, [rec["rotation_deg"][k] for k in ("yaw", "pitch", "roll")], atol=1e-6)
            assert np.allclose(T[:3, 3] - P[:3, 3], rec["translation_m"], atol=1e-9)
            ang.append(a)
            tr.append(T[:3, 3] - P[:3, 3])
    ang, tr = np.array(ang), np.array(tr)
    n = len(ang)
    assert n >= 60
    # std within ~4 standard errors of the configured magnitude (rejections near walls shrink
    # translations a little), mean near zero
    for got, want in ((ang.std(0), cfg.perturb.rotation_deg), (tr.std(0), cfg.perturb.translation_m)):
        assert np.all(np.abs(got / np.array(want) - 1) < 4 / np.sqrt(2 * n) + 0.05), (got, want)
    assert np.all(np.abs(ang.mean(0)) < 4 * np.array(cfg.perturb.rotation_deg) / np.sqrt(n))


def test_webdataset_reads_back_the_rendered_arrays(dataset, sims):
    import webdataset as wds

    cfg = _cfg(dataset)
    K = intrinsics(cfg)
    for s in _sequences(dataset):
        sim = sims[s["scene_id"]]
        url = str(dataset / SHARD_DIR / s["shard"])
        samples = list(wds.WebDataset(url, shardshuffle=False).decode("rgb8"))
        assert len(samples) == s["num_frames"]
        assert [x["__key__"] for x in samples] == [f"{s['id']}/{i:06d}" for i in range(s["num_frames"])]
        for x in samples[::7]:
            T = np.array(x["json"]["cam2world"])
            rgb, depth = sim.render(K, 64, 48, T)
            depth = np.where(depth <= cfg.perturb.max_depth_m, depth, 0)
            assert x["rgb.png"].dtype == np.uint8 and np.array_equal(x["rgb.png"], rgb)
            assert x["depth.npy"].dtype == np.float32 and np.array_equal(x["depth.npy"], depth)
            assert np.allclose(x["json"]["K"], K) and x["json"]["is_keyframe"] is True


@pytest.mark.parametrize("workers", [1, 2])
def test_resume_after_kill_equals_uninterrupted_run(dataset, tmp_path, workers):
    out = tmp_path / "killed"
    proc = subprocess.Popen(_cli(out, "--workers", str(workers)), env=ENV, cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    records = lambda: sorted((out / SHARD_DIR).glob("*.json")) if (out / SHARD_DIR).is_dir() else []
    deadline = time.time() + 240
    while not records() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)  # the driver only: its workers must die with it
    proc.wait()
    time.sleep(2.0)
    ref = _dataset_bytes(dataset)
    written = sorted(p.name for p in (out / SHARD_DIR).iterdir())
    time.sleep(1.0)
    assert sorted(p.name for p in (out / SHARD_DIR).iterdir()) == written, "a worker outlived the killed driver"
    # no visible partial shard: every visible tar is complete (identical to the reference)
    for name, data in _dataset_bytes(out).items():
        assert data == ref[name], f"visible shard {name} differs from the uninterrupted run"
    assert len(records()) == 1  # killed with one sequence finished and one not
    subprocess.run(_cli(out), check=True, env=ENV, cwd=REPO, timeout=300)
    assert _dataset_bytes(out) == ref
    assert _sequences(out) == _sequences(dataset)
    assert not list((out / SHARD_DIR).glob(".*.tmp"))
    # a third run finds nothing to do and changes nothing
    before = {p: p.stat().st_mtime_ns for p in (out / SHARD_DIR).iterdir()}
    subprocess.run(_cli(out), check=True, env=ENV, cwd=REPO, timeout=120)
    assert {p: p.stat().st_mtime_ns for p in (out / SHARD_DIR).iterdir()} == before


def test_deterministic_and_independent_of_workers(dataset, tmp_path):
    out = tmp_path / "two_workers"
    generate(_cfg(out), workers=2)
    assert _dataset_bytes(out) == _dataset_bytes(dataset)
    assert _sequences(out) == _sequences(dataset)
    # a different seed gives different poses
    other = tmp_path / "seed1"
    generate(_cfg(other, ["seed=1", "scenes.count=1"]))
    a = _frames(dataset, _sequences(dataset)[0])[3].cam2world
    b = _frames(other, _sequences(other)[0])[3].cam2world
    assert not np.allclose(a, b)


def test_array_job_split_and_merge(dataset, tmp_path):
    out = tmp_path / "array"
    for i in range(2):
        subprocess.run(_cli(out, "--shard-index", str(i), "--num-shards", "2"), check=True, env=ENV, cwd=REPO, timeout=300)
    assert _dataset_bytes(out) == _dataset_bytes(dataset)
    subprocess.run([sys.executable, "-m", "datagen", "merge", str(out)], check=True, env=ENV, cwd=REPO)
    m = read_manifest(out)
    assert m["complete"] and m["sequences"] == _sequences(dataset)
    # more array tasks than scenes: said at start (it ended "no sequences were generated", exit 1,
    # as if generation had failed), naming both counts, before the folder exists
    r = _run(_cli(tmp_path / "too_many", "--shard-index", "2", "--num-shards", "3"))
    assert r.returncode == 2 and "--num-shards 3 is more than the 2 scene(s)" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "too_many").exists()


def test_corrupt_scene_is_skipped_with_reason(dataset, tmp_path):
    cache = tmp_path / "scenes"
    shutil.copytree(dataset / "scenes", cache)
    glb = cache / "proc-apartment-0" / "proc-apartment-0.glb"
    glb.write_bytes(glb.read_bytes()[:200])  # truncated file
    out = tmp_path / "corrupt"
    manifest = generate(_cfg(out, [f"scenes.cache_dir={cache}"]))
    assert [s["id"] for s in manifest["sequences"]] == ["proc-multi-floor-1_000"]
    (skip,) = manifest["skipped"]
    assert skip["scene_id"] == "proc-apartment-0" and skip["sequence_id"] == "proc-apartment-0_000"
    assert "could not be opened" in skip["reason"] and "proc-apartment-0" in skip["reason"]
    # unreadable files are not a property of the scene: not final, a rerun retries them
    assert skip["retried"] is True and manifest["complete"] is False and manifest["planned_sequences"] == 2
    # the healthy scene's sequence is exactly the reference one
    assert (out / SHARD_DIR / "train-000001.tar").read_bytes() == (dataset / SHARD_DIR / "train-000001.tar").read_bytes()


def test_config_mismatch_is_refused(tmp_path):
    from datagen.generate import prepare_output
    from slamformer.core.config import ConfigError

    out = tmp_path / "mismatch"
    prepare_output(_cfg(out))
    prepare_output(_cfg(out))  # same config: fine (a resume)
    with pytest.raises(ConfigError, match="another config"):
        prepare_output(_cfg(out, ["seed=5"]))


# ---------------------------------------------------------------- validate and inspect
def _copy_with(dataset: Path, dst: Path, shard: str, edit) -> Path:
    """Copy the dataset, rewriting one shard's samples through edit(key, members) -> members | None,
    as if the generator had written them (the manifest's digest of that shard follows, so only
    the content checks can tell)."""
    shutil.copytree(dataset, dst, ignore=shutil.ignore_patterns("scenes", "inspect"))
    path = dst / SHARD_DIR / shard
    samples = list(iter_shard(path))
    with tarfile.open(path, "w") as tar:
        for s in samples:
            members = edit(s["__key__"], {k: v for k, v in s.items() if not k.startswith("__")})
            if members is None:
                continue
            for ext, data in members.items():
                ti = tarfile.TarInfo(f"{s['__key__']}.{ext}")
                ti.size = len(data)
                tar.addfile(ti, io.BytesIO(data))
    m = json.loads((dst / "manifest.json").read_text())
    data = path.read_bytes()
    m["shard_digests"][shard] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def _edit_json(target_key, fn):
    def edit(key, members):
        if key == target_key:
            info = json.loads(members["json"])
            fn(info)
            members["json"] = json.dumps(info).encode()
        return members
    return edit


def test_validate_passes_on_generated_dataset(dataset):
    from datagen.validate import validate_dataset

    assert validate_dataset(dataset) == []
    r = subprocess.run([sys.executable, "-m", "datagen", "validate", str(dataset)], env=ENV, cwd=REPO,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_validate_catches_a_wrong_pose(dataset, tmp_path):
    from scipy.spatial.transform import Rotation

    seq = _sequences(dataset)[0]
    key = f"{seq['id']}/000010"

    def turn(info):  # still a rigid pose, but 3 degrees off: only reprojection can tell
        T = np.array(info["cam2world"])
        T[:3, :3] = T[:3, :3] @ Rotation.from_euler("y", 3, degrees=True).as_matrix()
        info["cam2world"] = T.tolist()

    bad = _copy_with(dataset, tmp_path / "turned", seq["shard"], _edit_json(key, turn))
    r = subprocess.run([sys.executable, "-m", "datagen", "validate", str(bad)], env=ENV, cwd=REPO,
                       capture_output=True, text=True)
    # the pair that disagrees is named: the turned frame and its predecessor or successor
    assert r.returncode == 1 and "reprojection" in r.stderr and f"'{key}'" in r.stderr, r.stderr


def test_validate_catches_schema_and_depth_problems(dataset, tmp_path):
    from datagen.validate import validate_dataset
    from slamformer.core.geometry import unproject_depth

    seq = _sequences(dataset)[1]

    def scale(info):
        T = np.array(info["cam2world"])
        T[:3, :3] *= 1.01
        info["cam2world"] = T.tolist()

    bad = _copy_with(dataset, tmp_path / "scaled", seq["shard"], _edit_json(f"{seq['id']}/000004", scale))
    (p,) = validate_dataset(bad)
    assert f"sample '{seq['id']}/000004'" in p and "orthonormal" in p

    def ray_length(key, members):  # store ray length instead of z-depth in one frame
        if key == f"{seq['id']}/000007":
            d = np.load(io.BytesIO(members["depth.npy"]))
            K = np.array(json.loads(members["json"])["K"])
            buf = io.BytesIO()
            np.save(buf, np.linalg.norm(unproject_depth(d, K), axis=-1).astype(np.float32))
            members["depth.npy"] = buf.getvalue()
        return members

    problems = validate_dataset(_copy_with(dataset, tmp_path / "raylen", seq["shard"], ray_length))
    assert problems and all(f"{seq['id']}/00000" in p and "reprojection" in p for p in problems)

    drop = lambda key, m: None if key == f"{seq['id']}/000003" else m
    problems = validate_dataset(_copy_with(dataset, tmp_path / "dropped", seq["shard"], drop))
    assert any("out of order" in p and f"{seq['id']}/000004" in p for p in problems)
    assert any("the manifest says" in p for p in problems)


def test_inspect_writes_summary_and_pictures(dataset, tmp_path):
    from PIL import Image

    out = tmp_path / "inspect"
    r = subprocess.run([sys.executable, "-m", "datagen", "inspect", str(dataset), "--out", str(out)], env=ENV,
                       cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "sequences: 2, frames:" in r.stdout and "skipped: 0" in r.stdout
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == ["contact_proc-apartment-0_000.png", "contact_proc-multi-floor-1_000.png",
                     "map_proc-apartment-0.png", "map_proc-multi-floor-1.png", "quality.png"]
    assert (out / "quality.txt").is_file()  # the distributions behind quality.png, as numbers
    for n in names:
        im = np.asarray(Image.open(out / n).convert("L"))
        assert im.shape[0] > 200 and im.std() > 5  # a drawn picture, not a blank canvas


def test_hm3d_source(dataset, tmp_path):
    """configs/datagen/hm3d.yaml on an HM3D-layout tree (the procedural scenes written with HM3D
    file names by the HM3D reader's own writer)."""
    from datagen.scenes.hm3d import write_scene_folder
    from datagen.validate import validate_dataset

    root = tmp_path / "hm3d"
    for i, folder in enumerate(sorted((dataset / "scenes").iterdir())):
        write_scene_folder(load_description(folder), root, "train", i)
    (root / "train" / "00007-brokenScene").mkdir()  # a folder without files: not a scene
    out = tmp_path / "hm3d_out"
    cfg = load_config(DatagenConfig, REPO / "configs" / "datagen" / "hm3d_224.yaml",
                      [f"out={out}", f"scenes.root={root}", "num_trajectories=2", *TINY[3:], "sim.agent_radius=0.18"])
    manifest = generate(cfg)
    assert manifest["complete"] and len(manifest["sequences"]) == 2, manifest["skipped"]
    assert manifest["source"]["scenes"] == "hm3d" and manifest["source"]["root"] == str(root)
    assert all(s["start_goal_geodesic_m"] >= 10.0 and len(s["regions"]) >= 2 for s in manifest["sequences"])
    assert validate_dataset(out) == []


# ---------------------------------------------------------------- no success for a wrong or empty dataset
def _run(args, **kw):
    return subprocess.run(args, env=ENV, cwd=REPO, capture_output=True, text=True, timeout=300, **kw)


@pytest.mark.parametrize("override,message", [
    ("sim.backend=nope", "unknown backend 'nope'"),
    ("sim.backend=habitat", "needs habitat-sim"),
    ("scenes.presets=[apartment,castle]", "unknown preset 'castle'"),
    ("scenes.params={rooms_typo: 3}", "rooms_typo"),
])
def test_config_and_environment_errors_stop_at_start_up(tmp_path, override, message):
    if override == "sim.backend=habitat":
        import importlib.util

        if importlib.util.find_spec("habitat_sim") is not None:
            pytest.skip("habitat-sim is installed here")
    out = tmp_path / "out"
    r = _run(_cli(out, extra=[override]))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], r.stderr
    assert not (out / SHARD_DIR).exists()  # no per-scene record, permanent or not


def test_fixing_an_unreadable_scene_keeps_every_sequence_identity(dataset, tmp_path):
    """HM3D scenes: one truncated GLB on the first run, repaired before the second. The other
    scene's sequence keeps its index and shard, the repaired one is generated into its own, and
    the record of one job never counts for another."""
    from datagen.scenes.hm3d import write_scene_folder
    from datagen.validate import validate_dataset

    root = tmp_path / "hm3d"
    folders = [write_scene_folder(load_description(f), root, "train", i)
               for i, f in enumerate(sorted((dataset / "scenes").iterdir()))]
    first = min(folders, key=lambda f: f.name.split("-", 1)[1])  # sorts first by scene id: index 0
    sid = first.name.split("-", 1)[1]
    glb = first / f"{sid}.glb"
    good = glb.read_bytes()
    glb.write_bytes(good[: len(good) // 2])
    out = tmp_path / "out"
    cfg = load_config(DatagenConfig, REPO / "configs" / "datagen" / "hm3d_224.yaml",
                      [f"out={out}", f"scenes.root={root}", "num_trajectories=0", "trajectories_per_scene=1", *TINY[3:],
                       "sim.agent_radius=0.18"])
    m1 = generate(cfg)
    assert [(s["index"], s["shard"]) for s in m1["sequences"]] == [(1, "train-000001.tar")]
    (skip,) = m1["skipped"]
    assert skip["sequence_id"] == f"{sid}_000" and skip["retried"] and f"{sid}.glb" in skip["reason"]
    assert m1["complete"] is False
    other = (out / SHARD_DIR / "train-000001.tar").read_bytes()
    glb.write_bytes(good)  # repaired
    m2 = generate(cfg)
    assert m2["complete"] and m2["skipped"] == []
    assert [(s["index"], s["id"]) for s in m2["sequences"]] == [(0, f"{sid}_000"), (1, m1["sequences"][0]["id"])]
    assert m2["sequences"][1] == m1["sequences"][0]
    assert (out / SHARD_DIR / "train-000001.tar").read_bytes() == other  # kept, not regenerated
    assert validate_dataset(out) == []
    # a scene added to the root sorts first and renumbers the others: the records at their old
    # indices now belong to other sequences and count for nothing
    write_scene_folder(load_description(sorted((dataset / "scenes").iterdir())[0]), root, "train", 9, "0000000000A")
    m3 = generate(cfg)
    assert m3["complete"] and [(s["index"], s["id"]) for s in m3["sequences"]] == \
        [(0, "0000000000A_000"), (1, f"{sid}_000"), (2, m1["sequences"][0]["id"])]
    assert validate_dataset(out) == []


def test_a_run_without_sequences_fails_and_says_why(dataset, tmp_path):
    out = tmp_path / "empty"
    # (no pair is 400 m apart in these scenes: 20 geodesic queries find that as well as 200)
    r = _run(_cli(out, extra=["scenes.count=1", "start_goal.min_geodesic_m=400", "start_goal.max_geodesic_m=500",
                              "start_goal.max_tries=20", f"scenes.cache_dir={dataset / 'scenes'}"]))
    assert r.returncode == 1, r.stderr
    assert "no sequences were generated" in r.stderr and "no start/goal pair" in r.stderr and "Traceback" not in r.stderr
    (skip,) = read_manifest(out)["skipped"]
    assert skip["retried"] is False  # a property of the scene: final


def test_rerun_regenerates_a_truncated_or_corrupt_shard(dataset, tmp_path):
    out = tmp_path / "damaged"
    shutil.copytree(dataset, out, ignore=shutil.ignore_patterns("scenes", "inspect"))
    a, b = out / SHARD_DIR / "train-000000.tar", out / SHARD_DIR / "train-000001.tar"
    a.write_bytes(a.read_bytes()[: a.stat().st_size // 2])  # truncated
    data = bytearray(b.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte, same size
    b.write_bytes(bytes(data))
    manifest = generate(_cfg(out, [f"scenes.cache_dir={dataset / 'scenes'}"]))
    assert _dataset_bytes(out) == _dataset_bytes(dataset)
    assert manifest["sequences"] == _sequences(dataset)
    # finished: a rerun, merge, validate and inspect (pictures elsewhere) write nothing into it,
    # so the same works on read-only storage
    from datagen.inspect import inspect_dataset
    from datagen.validate import validate_dataset

    state = lambda: {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in sorted(out.rglob("*"))}
    before = state()
    generate(_cfg(out, [f"scenes.cache_dir={dataset / 'scenes'}"]))
    assert _run([sys.executable, "-m", "datagen", "merge", str(out)]).returncode == 0
    assert validate_dataset(out) == []
    inspect_dataset(out, out_dir=tmp_path / "pictures", max_sequences=1)
    assert state() == before


@pytest.mark.parametrize("damage", ["deleted", "truncated"])
def test_merge_never_rewrites_a_finished_manifest_with_a_shard_missing(dataset, tmp_path, damage):
    out = tmp_path / "damaged"
    shutil.copytree(dataset, out, ignore=shutil.ignore_patterns("scenes", "inspect"))
    manifest = (out / "manifest.json").read_bytes()
    shard = out / SHARD_DIR / "train-000001.tar"
    if damage == "deleted":
        shard.unlink()
    else:
        shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    r = _run([sys.executable, "-m", "datagen", "merge", str(out)])
    assert r.returncode == 1, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert f"{SHARD_DIR}/train-000001.tar (proc-multi-floor-1_000)" in lines[0], lines[0]
    assert ("missing" if damage == "deleted" else "truncated") in lines[0], lines[0]
    assert (out / "manifest.json").read_bytes() == manifest  # left as it was: complete, both sequences


def test_a_moved_dataset_reruns_where_it_lies(dataset, tmp_path):
    """The scene cache inside the dataset stores paths relative to itself; one written with
    absolute paths (older code) whose old place is gone is read from where it lies now. A
    copy with a damaged shard then regenerates it, instead of taking the scene for unusable."""
    for desc in (dataset / "scenes").glob("*/description.json"):
        d = json.loads(desc.read_text())
        stored = [d[k] for k in ("mesh_path", "semantic_txt_path", "semantic_mesh_path")] + \
            [d["metadata"][k] for k in ("rooms_json", "preview")]
        assert stored and not any(Path(v).is_absolute() for v in stored), stored
    out = tmp_path / "copied"
    shutil.copytree(dataset, out, ignore=shutil.ignore_patterns("inspect"))
    for desc in (out / "scenes").glob("*/description.json"):  # as an older copy would hold them
        d = json.loads(desc.read_text())
        gone = Path("/nonexistent/old_place/scenes") / desc.parent.name
        for k in ("mesh_path", "semantic_txt_path", "semantic_mesh_path"):
            d[k] = str(gone / d[k])
        for k in ("rooms_json", "preview"):
            d["metadata"][k] = str(gone / d["metadata"][k])
        desc.write_text(json.dumps(d))
    shard = out / SHARD_DIR / "train-000000.tar"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    r = _run(_cli(out))
    assert r.returncode == 0, r.stderr
    assert _dataset_bytes(out) == _dataset_bytes(dataset)
    m = read_manifest(out)
    assert m["complete"] and m["skipped"] == [] and m["sequences"] == _sequences(dataset)


def test_generate_and_convert_refuse_each_others_folders(dataset, tmp_path):
    from data_fixtures import make_dataset
    from test_convert_generic import build_folder

    build_folder(tmp_path / "src", np.random.default_rng(3))
    converted = tmp_path / "converted"
    assert _run([sys.executable, "-m", "training.data.convert", "--dataset", "folder", "--root",
                 str(tmp_path / "src"), "--out", str(converted), "--quiet"]).returncode == 0
    generated = tmp_path / "generated"
    shutil.copytree(dataset, generated, ignore=shutil.ignore_patterns("scenes", "inspect"))
    foreign = make_dataset(tmp_path / "foreign", {"s-0": 2})
    files = lambda folder: {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}  # noqa: E731
    convert = lambda out: [sys.executable, "-m", "training.data.convert", "--dataset", "folder",  # noqa: E731
                           "--root", str(tmp_path / "src"), "--out", str(out)]
    for args, folder, holds in ((_cli(converted), converted, "made by training.data.convert (convert/header.json)"),
                                (_cli(foreign), foreign, "of another producer"),
                                (convert(generated), generated, "made by 'datagen generate' (run.json)")):
        before = files(folder)
        r = _run(args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), (args, r.stderr)
        assert str(folder) in lines[0] and holds in lines[0], lines[0]
        assert files(folder) == before


def test_user_mistakes_end_without_a_traceback(dataset, tmp_path):
    afile = tmp_path / "a_file"
    afile.write_text("x")
    for args in (_cli(afile), _cli(afile / "sub"),
                 [sys.executable, "-m", "datagen", "validate", str(tmp_path / "missing")],
                 [sys.executable, "-m", "datagen", "inspect", str(tmp_path / "missing")],
                 [sys.executable, "-m", "datagen", "inspect", str(dataset), "--out", str(afile)],
                 [sys.executable, "-m", "datagen", "merge", str(tmp_path)],
                 *([_cli(Path("/sys/kernel/slamformer_test_out")),  # a folder nobody may write in, root included
                    [sys.executable, "-m", "datagen", "inspect", str(dataset), "--out", "/sys/kernel/slamformer_test_out"]]
                   if Path("/sys/kernel").is_dir() else [])):
        r = _run(args)
        assert r.returncode in (1, 2) and "Traceback" not in r.stderr, (args, r.stderr)
        assert str(afile) in r.stderr or str(tmp_path) in r.stderr or "/sys/kernel" in r.stderr, (args, r.stderr)


def test_ctrl_c_says_interrupted_and_exits_130(dataset, tmp_path):
    out = tmp_path / "interrupted"
    proc = subprocess.Popen(_cli(out, "--workers", "2", extra=[f"scenes.cache_dir={dataset / 'scenes'}"]), env=ENV,
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.time() + 120
    while not (out / "run.json").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    assert proc.poll() is None, "the run finished before it could be interrupted"
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground group
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "rerun" in err and "Traceback" not in err, err
