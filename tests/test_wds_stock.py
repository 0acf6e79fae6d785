"""Our shards read with stock webdataset: the README's few lines with `datagen.shards.wds_decoders`
give every frame's rgb, depth, K and cam2world exactly as the project's own reader
(`iter_shard` + `decode_sample`) does; webdataset's own `.decode("rgb8")` does not (why the
decoder exists)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import webdataset as wds

from data_fixtures import make_frames
from datagen.shards import decode_sample, encode_info, encode_rgb, iter_shard, shard_name, write_shard

TESTS = Path(__file__).resolve().parent
SEQUENCES = {"scene_a-000": 3, "scene_b-001": 2}


def read_with_stock_webdataset(url):
    """The README's lines, as they stand there."""
    import webdataset as wds
    from datagen.shards import wds_decoders

    dataset = wds.WebDataset(url, shardshuffle=False).decode(*wds_decoders).to_tuple(
        "__key__", "rgb.jpg;rgb.png", "depth.png;depth.npy;depth.exr", "json")
    for key, rgb, depth_m, info in dataset:  # uint8 (H, W, 3) RGB; float32 (H, W) metres, 0 = invalid
        K, cam2world = info["K"], info["cam2world"]  # float64 (3, 3) pixels, (4, 4) camera to world
        yield key, rgb, depth_m, K, cam2world, info


def _write(tmp_path: Path, rgb_format: str, depth_format: str) -> tuple[Path, dict]:
    rng = np.random.default_rng(7)
    sources = {sid: make_frames(n, rng) for sid, n in SEQUENCES.items()}
    path = tmp_path / "shards" / shard_name("train", 0)
    if depth_format != "exr":
        write_shard(path, sources.items(), rgb_format=rgb_format, depth_format=depth_format)
        return path, sources
    from convert_fixtures import write_exr

    encoded = {}  # converters pass source members through: depth.exr as OpenEXR wrote it
    for sid, frames in sources.items():
        encoded[sid] = []
        for f in frames:
            write_exr(tmp_path / "d.exr", f.depth_m)
            ext, rgb = encode_rgb(f.rgb, rgb_format)
            encoded[sid].append({ext: rgb, "depth.exr": (tmp_path / "d.exr").read_bytes(),
                                 "json": encode_info(f.K, f.cam2world, 64, 48, f.timestamp)})
    write_shard(path, encoded.items())
    return path, sources


def compare_with_project_reader(path: str) -> int:
    """Every frame of the shard at `path`, read both ways, equal exactly; the number of frames."""
    ours = [decode_sample(s) for s in iter_shard(path)]
    stock = list(read_with_stock_webdataset(str(path)))
    assert [k for k, *_ in stock] == [f"{f.sequence_id}/{f.frame_index:06d}" for f in ours]
    for (key, rgb, depth_m, K, cam2world, info), f in zip(stock, ours):
        assert rgb.dtype == np.uint8 and rgb.shape == (48, 64, 3) and np.array_equal(rgb, f.rgb), key
        assert depth_m.dtype == np.float32 and np.array_equal(depth_m, f.depth_m), key
        assert K.dtype == cam2world.dtype == np.float64, key
        assert np.array_equal(K, f.K) and np.array_equal(cam2world, f.cam2world), key
        rest = lambda d: {k: v for k, v in d.items() if k not in ("K", "cam2world")}  # noqa: E731
        assert rest(info) == rest(f.info), key
    return len(ours)


@pytest.mark.parametrize("rgb_format,depth_format", [("jpg", "png"), ("png", "npy")])
def test_stock_webdataset_with_wds_decoders_reads_what_the_project_reads(tmp_path, rgb_format, depth_format):
    path, sources = _write(tmp_path, rgb_format, depth_format)
    assert compare_with_project_reader(str(path)) == sum(SEQUENCES.values())
    # and both hold what was written: metres (to the millimetre in depth.png), K, cam2world
    for key, rgb, depth_m, K, cam2world, _ in read_with_stock_webdataset(str(path)):
        src = sources[key.split("/")[0]][int(key.split("/")[1])]
        if rgb_format == "png":
            assert np.array_equal(rgb, src.rgb)
        tol = 0.0005 + 1e-6 if depth_format == "png" else 0.0
        assert np.abs(depth_m - src.depth_m).max() <= tol and np.array_equal(depth_m == 0, src.depth_m == 0)
        assert np.array_equal(K, src.K) and np.array_equal(cam2world, src.cam2world)


@pytest.mark.slow
def test_stock_webdataset_reads_depth_exr(tmp_path):
    """depth.exr (a member converters may pass through): OpenCV reads EXR only when built with
    it (the pip opencv-python-headless wheels are not) and with OPENCV_IO_ENABLE_OPENEXR=1 set
    before it is imported, hence a fresh interpreter."""
    pytest.importorskip("OpenEXR", reason="the openexr package writes the EXR fixture")
    path, _ = _write(tmp_path, "jpg", "exr")
    code = ("import cv2, numpy as np, test_wds_stock as t\n"
            "if cv2.imdecode(np.frombuffer(open(%r, 'rb').read(), np.uint8), cv2.IMREAD_ANYDEPTH) is None:\n"
            "    print('no EXR in this OpenCV')\n"
            "else:\n"
            "    print(t.compare_with_project_reader(%r))" % (str(tmp_path / "d.exr"), str(path)))
    r = subprocess.run([sys.executable, "-c", code], cwd=TESTS, capture_output=True, text=True, timeout=120,
                       env={**os.environ, "OPENCV_IO_ENABLE_OPENEXR": "1", "PYTHONPATH": str(TESTS.parent)})
    if r.stdout.strip() == "no EXR in this OpenCV":
        pytest.skip("this OpenCV build reads no EXR (neither can decode_sample here)")
    assert r.returncode == 0 and r.stdout.strip() == str(sum(SEQUENCES.values())), r.stderr


def test_plain_rgb8_decoding_gets_depth_wrong(tmp_path):
    """Without the decoder, webdataset reads depth.png (uint16 millimetres) as an 8-bit image:
    every depth beyond 0.255 m becomes 255, in three channels."""
    path, _ = _write(tmp_path, "jpg", "png")
    ours = [decode_sample(s) for s in iter_shard(path)]
    plain = list(wds.WebDataset(str(path), shardshuffle=False).decode("rgb8"))
    assert len(plain) == len(ours)
    for sample, f in zip(plain, ours):
        depth = sample["depth.png"]
        assert depth.dtype == np.uint8 and depth.shape == (48, 64, 3)
        mm = np.rint(f.depth_m * 1000.0)
        assert np.array_equal(depth[..., 0], np.minimum(mm, 255)) and (mm > 255).mean() > 0.99
        assert not np.allclose(depth[..., 0] / 1000.0, f.depth_m, atol=0.1)  # what a reader would take for metres
        assert isinstance(sample["json"]["K"], list)  # and the camera stays nested lists
