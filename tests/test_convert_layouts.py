"""Converters of the published training layouts (ScanNet, ARKitScenes, ScanNet++, HyperSim,
MVS-Synth, MegaDepth, BlendedMVS, the authors' HM3D): a fixture tree of each layout with
random images and known depths, poses and intrinsics round-trips exactly through the shards
(read back with plain webdataset); bad frames and scenes are counted; covisibility is remapped
to stored frame indices."""
from pathlib import Path

import numpy as np
import pytest

from convert_fixtures import (Expect, H, W, check_round_trip, frame, random_K, random_depth, random_pose, random_rgb,
                              write_depth_mm, write_exr, write_jpg, write_npy, write_png_rgb)
from slamformer.core.geometry import scale_intrinsics
from training.data.convert import convert_dataset


def save_cam(path: Path, K, T, style="pose"):
    path.parent.mkdir(parents=True, exist_ok=True)
    if style == "pose":
        np.savez(path, pose=T, intrinsics=K)
    elif style == "cam2world":
        np.savez(path, cam2world=T, intrinsics=K)
    else:
        np.savez(path, intrinsics=K, R_cam2world=T[:3, :3], t_cam2world=T[:3, 3])


# ---------------------------------------------------------------- ScanNet
def build_scannet(root: Path, rng) -> Expect:
    exp = Expect()
    for scene in ("scene0000_00", "scene0001_00"):
        d = root / "scans_train" / scene
        names = ["0", "20", "10", "30"]  # stored unsorted; natural order 0, 10, 20, 30
        frames = {}
        for b in names:
            K, T = random_K(rng), random_pose(rng)
            if scene == "scene0001_00" and b == "20":
                T[1, 1] = np.inf  # bad pose
            info = write_jpg(d / "color" / f"{b}.jpg", random_rgb(rng))
            depth = write_depth_mm(d / "depth" / f"{b}.png", random_depth(rng))
            save_cam(d / "cam" / f"{b}.npz", K, T)
            frames[b] = frame(b, info, depth, K, T, depth_member="depth.png",
                              depth_bytes=(d / "depth" / f"{b}.png").read_bytes())
        np.savez(d / "new_scene_metadata.npz", images=np.array(names))
        keep = ["0", "10", "30"] if scene == "scene0001_00" else ["0", "10", "20", "30"]
        exp.sequences[f"scannet-{scene}"] = [frames[b] for b in keep]
    exp.bad["scannet-scene0001_00"] = {"nonfinite_pose": 1}
    (root / "scans_train" / "scene0002_00" / "color").mkdir(parents=True)  # no metadata: skipped
    exp.skipped.append("scannet-scene0002_00")
    return exp


def test_scannet_round_trip(tmp_path):
    exp = build_scannet(tmp_path / "src", np.random.default_rng(10))
    convert_dataset("scannet", tmp_path / "src", tmp_path / "out")
    check_round_trip(tmp_path / "out", exp)


# ---------------------------------------------------------------- ARKitScenes
def build_arkit(root: Path, rng) -> Expect:
    exp = Expect()
    base = root / "Training"
    # scene A: images listed out of time order; K given for a 32x24 image (rescaled to the
    # 16x12 rgb); depth at 8x6 (nearest-upsampled to the rgb).
    d = base / "41069025"
    names = ["41069025_3036.500.png", "41069025_3036.400.png", "41069025_3036.600.png"]
    intr, traj, frames = [], [], {}
    for n in names:
        K32, T = random_K(rng) * np.array([[2, 1, 2], [1, 2, 2], [1, 1, 1]]), random_pose(rng)
        stem = n[:-4]
        info = write_jpg(d / "vga_wide" / f"{stem}.jpg", random_rgb(rng))
        low = np.round(rng.uniform(0.3, 5.0, (H // 2, W // 2)) * 1000).astype(np.uint16)
        import cv2
        (d / "lowres_depth").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(d / "lowres_depth" / f"{stem}.png"), low)
        depth = np.repeat(np.repeat(low, 2, 0), 2, 1).astype(np.float32) / np.float32(1000)
        intr.append([32, 24, K32[0, 0], K32[1, 1], K32[0, 2], K32[1, 2]])
        traj.append(T)
        frames[n] = frame(stem, info, depth, scale_intrinsics(K32, 0.5, 0.5), T, depth_member="depth.png",
                          timestamp=float(stem.split("_")[1]))
    coll = {0: [(1, 0.5), (2, 0.25)], 2: [(0, 0.75)]}
    np.savez(d / "new_scene_metadata.npz", images=np.array(names), intrinsics=np.array(intr), trajectories=np.array(traj),
             image_collection=np.array(coll, dtype=object))
    exp.sequences["arkitscenes-41069025"] = [frames[names[1]], frames[names[0]], frames[names[2]]]
    # positions by time: src1 -> 0, src0 -> 1, src2 -> 2
    exp.extra["arkitscenes-41069025"] = {"overlap": [[1, 0, 0.5], [1, 2, 0.25], [2, 1, 0.75]],
                                         "depth_resized_from": [[W // 2, H // 2]]}
    # scene B: four frames in order, frame 1's jpg missing; its overlap entries go.
    d = base / "41069042"
    names = [f"41069042_100.{i}00.png" for i in range(4)]
    intr, traj, frames = [], [], []
    for i, n in enumerate(names):
        K, T = random_K(rng), random_pose(rng)
        stem = n[:-4]
        rgb = random_rgb(rng)
        info = write_jpg(d / "vga_wide" / f"{stem}.jpg", rgb) if i != 1 else None
        depth = write_depth_mm(d / "lowres_depth" / f"{stem}.png", random_depth(rng))
        intr.append([W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        traj.append(T)
        if i != 1:
            frames.append(frame(stem, info, depth, K, T, depth_member="depth.png"))
    coll = {0: [(1, 0.5), (2, 0.4)], 3: [(2, 0.9)]}
    np.savez(d / "new_scene_metadata.npz", images=np.array(names), intrinsics=np.array(intr), trajectories=np.array(traj),
             image_collection=np.array(coll, dtype=object))
    exp.sequences["arkitscenes-41069042"] = frames
    exp.bad["arkitscenes-41069042"] = {"missing_file": 1}
    exp.extra["arkitscenes-41069042"] = {"overlap": [[0, 1, 0.4], [2, 1, 0.9]]}
    np.savez(base / "all_metadata.npz", scenes=np.array(["41069042", "41069025", "41069999"]))  # last: no folder
    exp.skipped.append("arkitscenes-41069999")
    return exp


def test_arkitscenes_round_trip(tmp_path):
    exp = build_arkit(tmp_path / "src", np.random.default_rng(11))
    convert_dataset("arkitscenes", tmp_path / "src", tmp_path / "out")
    check_round_trip(tmp_path / "out", exp)


# ---------------------------------------------------------------- ScanNet++
def build_scannetpp(root: Path, rng) -> Expect:
    exp = Expect()
    for scene in ("02455b3d20", "0a5c013435"):
        d = root / scene
        names = ["frame_000010.jpg", "DSC00002.JPG", "frame_000000.jpg", "DSC00001.JPG"]
        stems = [n.rsplit(".", 1)[0] for n in names]
        Ks, Ts, frames = [], [], {}
        for s in stems:
            K, T = random_K(rng), random_pose(rng)
            info = write_jpg(d / "images" / f"{s}.jpg", random_rgb(rng))
            empty = scene == "0a5c013435" and s == "DSC00002"
            depth = write_depth_mm(d / "depth" / f"{s}.png", np.zeros((H, W), np.float32) if empty else random_depth(rng))
            Ks.append(K)
            Ts.append(T)
            frames[s] = frame(s, info, depth, K, T, depth_member="depth.png")
        coll = {3: [(1, 0.6)], 2: [(0, 0.3)]}  # DSC00001 ~ DSC00002, frame_000000 ~ frame_000010
        np.savez(d / "new_scene_metadata.npz", images=np.array(stems), intrinsics=np.array(Ks), trajectories=np.array(Ts),
                 image_collection=np.array(coll, dtype=object))
        order = ["DSC00001", "DSC00002", "frame_000000", "frame_000010"]
        sid = f"scannetpp-{scene}"
        if scene == "0a5c013435":
            order.remove("DSC00002")
            exp.bad[sid] = {"empty_depth": 1}
            exp.extra[sid] = {"frame_groups": {"dslr": [0, 1], "iphone": [1, 3]}, "overlap": [[1, 2, 0.3]]}
        else:
            exp.extra[sid] = {"frame_groups": {"dslr": [0, 2], "iphone": [2, 4]}, "overlap": [[0, 1, 0.6], [2, 3, 0.3]]}
        exp.sequences[sid] = [frames[s] for s in order]
    np.savez(root / "all_metadata.npz", scenes=np.array(["02455b3d20", "0a5c013435"]))
    return exp


def test_scannetpp_round_trip(tmp_path):
    exp = build_scannetpp(tmp_path / "src", np.random.default_rng(12))
    convert_dataset("scannetpp", tmp_path / "src", tmp_path / "out")
    check_round_trip(tmp_path / "out", exp)


# ---------------------------------------------------------------- HM3D (authors)
def build_hm3d(root: Path, rng) -> Expect:
    exp = Expect(metric=False)
    for scene in ("00009-vLpv2VX547B", "00017-oEPjPNSPmzL"):
        d = root / scene
        d.mkdir(parents=True)
        frames = []
        for i in (10, 2, 1, 3):
            K, T = random_K(rng), random_pose(rng)
            if scene.startswith("00017") and i == 2:
                T[2, 3] = np.nan
            info = write_png_rgb(d / f"image_{i}.png", random_rgb(rng))
            depth = write_depth_mm(d / f"depth_{i}.png", random_depth(rng))
            save_cam(d / f"{i}.npz", K, T, style="Rt")
            frames.append((i, frame(str(i), info, depth, K, T, depth_member="depth.png")))
        frames.sort(key=lambda x: x[0])  # integer order: 1, 2, 3, 10
        sid = f"hm3d_authors-{scene}"
        exp.sequences[sid] = [f for i, f in frames if not (scene.startswith("00017") and i == 2)]
    exp.bad["hm3d_authors-00017-oEPjPNSPmzL"] = {"nonfinite_pose": 1}
    return exp


def test_hm3d_authors_round_trip(tmp_path):
    exp = build_hm3d(tmp_path / "src", np.random.default_rng(13))
    convert_dataset("hm3d_authors", tmp_path / "src", tmp_path / "out")
    check_round_trip(tmp_path / "out", exp)


# ---------------------------------------------------------------- HyperSim
def build_hypersim(root: Path, rng) -> Expect:
    exp = Expect()
    for scene, sub in (("ai_001_001", "cam_00"), ("ai_001_001", "cam_01")):
        d = root / scene / sub
        frames = []
        for i in range(4):
            b = f"{i:06d}_"
            K, T = random_K(rng), random_pose(rng)
            info = write_png_rgb(d / f"{b}rgb.png", random_rgb(rng))
            depth_m = random_depth(rng)
            depth_m[5, 5] = np.nan  # non-finite source depth -> invalid
            if sub == "cam_00" and i == 3:
                T = np.zeros((4, 4))  # a placeholder pose: finite but not rigid
            save_cam(d / f"{b}cam.npz", K, T)
            if sub == "cam_00" and i == 3:
                np.save(d / f"{b}depth.npy", depth_m)
                continue
            if sub == "cam_01" and i == 2:
                continue  # no depth file
            np.save(d / f"{b}depth.npy", depth_m)
            frames.append(frame(f"{i:06d}", info, np.nan_to_num(depth_m, nan=0.0), K, T, depth_member="depth.npy"))
        exp.sequences[f"hypersim-{scene}-{sub}"] = frames
    exp.bad["hypersim-ai_001_001-cam_01"] = {"missing_file": 1}
    exp.bad["hypersim-ai_001_001-cam_00"] = {"invalid_pose": 1}
    return exp


def test_hypersim_round_trip(tmp_path):
    exp = build_hypersim(tmp_path / "src", np.random.default_rng(14))
    convert_dataset("hypersim", tmp_path / "src", tmp_path / "out")
    check_round_trip(tmp_path / "out", exp)


# ---------------------------------------------------------------- MVS-Synth
def build_mvs_synth(root: Path, rng) -> Expect:
    exp = Expect(metric=False)
    for scene in ("0000", "0001"):
        d = root / scene
        frames = []
        for i in range(3):
            b = f"{i:04d}"
            K, T = random_K(rng), random_pose(rng)
            info = write_jpg(d / "rgb" / f"{b}.jpg", random_rgb(rng))
            depth = rng.uniform(1.0, 400.0, (H, W)).astype(np.float32)
            depth[0, :2] = rng.uniform(1001, 5000, 2)  # sky: above 1000
            depth[11, 15] = np.inf
            if scene == "0001" and i == 1:
                depth[:] = 2000.0  # all beyond 1000: empty after the cut
            write_npy(d / "depth" / f"{b}.npy", depth)
            save_cam(d / "cam" / f"{b}.npz", K, T)
            finite = depth[np.isfinite(depth)]
            cut = np.sort(finite)[int(np.ceil(0.98 * (finite.size - 1)))]  # values above the 98th percentile go
            want = np.where(np.isfinite(depth) & (depth < cut) & (depth <= 1000), depth, 0).astype(np.float32)
            if not (scene == "0001" and i == 1):
                # the cut removes ordinary far pixels too, not only the sky and the inf
                assert (np.isfinite(depth) & (depth <= 1000) & (want == 0)).sum() >= 1
                frames.append(frame(b, info, want, K, T, depth_member="depth.npy"))
        exp.sequences[f"mvs_synth-{scene}"] = frames
    exp.bad["mvs_synth-0001"] = {"empty_depth": 1}
    return exp


def test_mvs_synth_round_trip(tmp_path):
    exp = build_mvs_synth(tmp_path / "src", np.random.default_rng(15))
    convert_dataset("mvs_synth", tmp_path / "src", tmp_path / "out")
    check_round_trip(tmp_path / "out", exp)


# ---------------------------------------------------------------- MegaDepth
def build_megadepth(root: Path, rng) -> Expect:
    exp = Expect(metric=False)
    scenes = ["0001 0", "0015 0", "0002 1"]
    images, sets = [], []
    for si, sc in enumerate(scenes):
        scene, sub = sc.split()
        d = root / scene / sub
        names = [f"{1000 + 7 * si + i}_{i}" for i in range(4)]
        frames = []
        for i, n in enumerate(names):
            K, T = random_K(rng), random_pose(rng)
            info = write_jpg(d / f"{n}.jpg", random_rgb(rng))
            depth = write_exr(d / f"{n}.exr", random_depth(rng))
            if not (sc == "0002 1" and i == 2):
                save_cam(d / f"{n}.npz", K, T, style="cam2world")  # frame 2 of 0002/1: no camera file
                frames.append(frame(n, info, depth, K, T, depth_member="depth.npy"))
        first = len(images)
        images.extend(names)
        sets.append([si, first + 3, first + 0, first + 2])
        sets.append([si, first + 1, first + 2])
        sid = f"megadepth-{scene}-{sub}"
        if scene != "0015":
            exp.sequences[sid] = frames
    np.savez(root / "megadepth_sets_64.npz", scenes=np.array(scenes), images=np.array(images), sets=np.array(sets, dtype=object))
    exp.extra["megadepth-0001-0"] = {"covisible_sets": [[3, 0, 2], [1, 2]]}
    exp.extra["megadepth-0002-1"] = {"covisible_sets": [[2, 0]]}  # frame 2 dropped: [3, 0] and [1] left
    exp.bad["megadepth-0002-1"] = {"missing_file": 1}
    exp.skipped.append("megadepth-0015-0")
    return exp


def test_megadepth_round_trip_and_held_out(tmp_path):
    pytest.importorskip("OpenEXR", reason="the openexr package writes the EXR fixture")
    exp = build_megadepth(tmp_path / "src", np.random.default_rng(16))
    convert_dataset("megadepth", tmp_path / "src", tmp_path / "out")
    check_round_trip(tmp_path / "out", exp)
    m = convert_dataset("megadepth", tmp_path / "src", tmp_path / "val", split="val")
    assert [s["id"] for s in m["sequences"]] == ["megadepth-0015-0"]
    m = convert_dataset("megadepth", tmp_path / "src", tmp_path / "all", include_held_out=True)
    assert [s["id"] for s in m["sequences"]] == ["megadepth-0001-0", "megadepth-0002-1", "megadepth-0015-0"]


# ---------------------------------------------------------------- BlendedMVS
def build_blendedmvs(root: Path, rng) -> Expect:
    import h5py

    exp = Expect(metric=False)
    root.mkdir(parents=True)
    with h5py.File(root / "new_overlap.h5", "w") as f:
        for scene in ("5a3ca9cb270f0e3f14d0eddb", "5a48ba95c7dab83a7d7b44ed"):
            d = root / scene
            frames = []
            bad = scene.startswith("5a48")
            for i in range(4):
                b = f"{i:08d}"
                K, T = random_K(rng), random_pose(rng)
                info = write_jpg(d / f"{b}.jpg", random_rgb(rng))
                if bad and i == 0:
                    (d / f"{b}.exr").write_bytes(b"not an exr")
                    depth = None
                else:
                    depth = write_exr(d / f"{b}.exr", random_depth(rng))
                save_cam(d / f"{b}.npz", K, T, style="Rt")
                if depth is not None:
                    frames.append(frame(b, info, depth, K, T, depth_member="depth.npy"))
            g = f.create_group(scene)
            # basenames listed in another order than the folder; S[i, j] over basenames
            g.create_dataset("basenames", data=[b"00000002", b"00000000", b"00000001", b"00000003"])
            g.create_dataset("indices", data=np.array([[0, 1, 3], [1, 2, 0]]))
            g.create_dataset("values", data=np.array([0.5, 0.25, 0.75]))
            g.attrs["shape"] = (4, 4)
            sid = f"blendedmvs-{scene}"
            exp.sequences[sid] = frames
            # (2,0,.5), (0,1,.25), (3,2,.75) in folder positions
            exp.extra[sid] = {"overlap": [[0, 1, 0.25], [2, 0, 0.5], [3, 2, 0.75]] if not bad else [[2, 1, 0.75]]}
        f.create_group("5b000000000000000000000a")  # listed but no folder: skipped
    exp.bad["blendedmvs-5a48ba95c7dab83a7d7b44ed"] = {"unreadable_depth": 1}
    exp.skipped.append("blendedmvs-5b000000000000000000000a")
    return exp


def test_blendedmvs_round_trip(tmp_path):
    pytest.importorskip("OpenEXR", reason="the openexr package writes the EXR fixture")
    exp = build_blendedmvs(tmp_path / "src", np.random.default_rng(17))
    convert_dataset("blendedmvs", tmp_path / "src", tmp_path / "out")
    check_round_trip(tmp_path / "out", exp)
