"""The shard format: frames written by datagen.shards read back exactly with plain webdataset."""
import json

import numpy as np
import pytest
import webdataset as wds

from datagen import shards
from datagen.shards import Frame, ShardFormatError


def make_frames(n, rng, H=12, W=16):
    out = []
    for i in range(n):
        depth = rng.uniform(0.3, 9.0, (H, W)).astype(np.float32)
        depth[0, :3] = 0.0  # invalid pixels stay invalid
        out.append(Frame(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth,
                         np.array([[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]]),
                         np.eye(4) + np.pad(rng.normal(size=(3, 1)), ((0, 1), (3, 0))),
                         timestamp=0.1 * i, is_keyframe=i % 2 == 0, meta={"planned_cam2world": np.eye(4)}))
    return out


@pytest.mark.parametrize("depth_format", ["png", "npy"])
def test_round_trip_with_plain_webdataset(tmp_path, depth_format):
    rng = np.random.default_rng(0)
    seqs = {"scene_a-000": make_frames(4, rng), "scene_b-001": make_frames(3, rng)}
    path = tmp_path / "shards" / shards.shard_name("train", 0)
    summary = shards.write_shard(path, seqs.items(), rgb_format="png", depth_format=depth_format)
    assert summary == [{"id": "scene_a-000", "num_frames": 4}, {"id": "scene_b-001", "num_frames": 3}]
    keys = []
    for sample in wds.WebDataset(str(path), shardshuffle=False):
        f = shards.decode_sample(sample)
        src = seqs[f.sequence_id][f.frame_index]
        keys.append(sample["__key__"])
        assert np.array_equal(f.rgb, src.rgb)
        if depth_format == "npy":
            assert np.array_equal(f.depth_m, src.depth_m)
        else:
            assert np.abs(f.depth_m - src.depth_m).max() <= 0.0005 + 1e-6
            assert np.array_equal(f.depth_m == 0, src.depth_m == 0)
        assert np.array_equal(f.K, src.K) and np.array_equal(f.cam2world, src.cam2world)
        assert f.info["is_keyframe"] == src.is_keyframe and f.info["timestamp"] == pytest.approx(src.timestamp)
        assert f.info["planned_cam2world"] == np.eye(4).tolist()
    # frames in order, sequences whole
    assert keys == [f"scene_a-000/{i:06d}" for i in range(4)] + [f"scene_b-001/{i:06d}" for i in range(3)]
    assert [s["__key__"] for s in shards.iter_shard(path)] == keys


def test_same_frames_give_identical_bytes(tmp_path):
    a = make_frames(2, np.random.default_rng(1))
    b = make_frames(2, np.random.default_rng(1))
    shards.write_shard(tmp_path / "a.tar", [("s", a)])
    shards.write_shard(tmp_path / "b.tar", [("s", b)])
    assert (tmp_path / "a.tar").read_bytes() == (tmp_path / "b.tar").read_bytes()


def test_interrupted_write_leaves_no_visible_shard(tmp_path):
    frames = make_frames(3, np.random.default_rng(2))

    def failing():
        yield frames[0]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        shards.write_shard(tmp_path / "shards" / "train-000000.tar", [("s", failing())])
    assert list((tmp_path / "shards").iterdir()) == []


def test_bad_inputs_are_named(tmp_path):
    f = make_frames(1, np.random.default_rng(3))[0]
    with pytest.raises(ShardFormatError, match="sequence id"):
        shards.sample_key("a.b", 0)
    with pytest.raises(ShardFormatError, match="depth shape"):
        shards.encode_frame(Frame(f.rgb, f.depth_m[:-1], f.K, f.cam2world))
    with pytest.raises(ShardFormatError, match="non-finite"):
        shards.encode_frame(Frame(f.rgb, f.depth_m, f.K, np.full((4, 4), np.nan)))
    with pytest.raises(ShardFormatError, match=r"x\.tar: sample 's/000000': no depth"):
        shards.decode_sample({"__key__": "s/000000", "__url__": "x.tar", "rgb.png": shards.encode_frame(f, "png")["rgb.png"]})
    (tmp_path / "broken.tar").write_bytes(b"not a tar at all" * 100)
    with pytest.raises(ShardFormatError, match="broken.tar"):
        list(shards.iter_shard(tmp_path / "broken.tar"))


def test_manifest_round_trip_and_errors(tmp_path):
    seqs = [{"id": "a", "shard": "train-000000.tar", "num_frames": 4}, {"id": "b", "shard": "train-000000.tar", "num_frames": 3},
            {"id": "c", "shard": "train-000001.tar", "num_frames": 5}]
    shards.write_manifest(tmp_path, {"seed": 1, "sequences": seqs})
    m = shards.read_manifest(tmp_path)
    assert m["totals"] == {"sequences": 3, "frames": 12, "shards": 2}
    assert [p.name for p in shards.shard_paths(tmp_path, m)] == ["train-000000.tar", "train-000001.tar"]
    (tmp_path / "manifest.json").write_text(json.dumps({"format_version": 99}))
    with pytest.raises(ShardFormatError, match="format_version"):
        shards.read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{")
    with pytest.raises(ShardFormatError, match="manifest.json: not valid JSON"):
        shards.read_manifest(tmp_path)


def _round_trip_depth(depth_m: np.ndarray, depth_format: str) -> np.ndarray:
    ext, data = shards.encode_depth(depth_m, depth_format)
    rgb_ext, rgb = shards.encode_rgb(np.zeros((*depth_m.shape, 3), np.uint8), "png")
    info = shards.encode_info(np.eye(3), np.eye(4), depth_m.shape[1], depth_m.shape[0])
    return shards.decode_sample({"__key__": "s/000000", ext: data, rgb_ext: rgb, "json": info}).depth_m


# value written -> value read back (0 = invalid), per format; hand-computed from the documented rule:
# PNG holds round(m * 1000) millimetres in a uint16, so beyond 65.535 m is invalid, never clipped;
# npy holds float32 metres exactly; both store non-finite and negative values as invalid.
DEPTH_CASES = [
    (1.25, 1.25, 1.25), (65.535, 65.535, 65.535), (65.5354, 65.535, 65.5354), (65.5356, 0.0, 65.5356),
    (70.0, 0.0, 70.0), (1e6, 0.0, 1e6), (np.nan, 0.0, 0.0), (np.inf, 0.0, 0.0), (-np.inf, 0.0, 0.0),
    (-0.5, 0.0, 0.0), (-70.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0004, 0.0, 0.0004),
]


@pytest.mark.parametrize("depth_format", ["png", "npy"])
def test_depth_outside_the_range_becomes_invalid(depth_format):
    written = np.array([c[0] for c in DEPTH_CASES], np.float32).reshape(1, -1)
    want = np.array([c[1 if depth_format == "png" else 2] for c in DEPTH_CASES], np.float32).reshape(1, -1)
    got = _round_trip_depth(written, depth_format)
    assert got.dtype == np.float32 and np.isfinite(got).all()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    if depth_format == "npy":  # what is stored, not only what the reader makes of it
        import io

        stored = np.load(io.BytesIO(shards.encode_depth(written, "npy")[1]))
        assert stored.dtype == np.float32 and np.array_equal(stored, want)


def test_decoding_a_foreign_npy_invalidates_non_finite_and_negative_depth():
    import io

    buf = io.BytesIO()
    np.save(buf, np.array([[2.0, np.nan, -1.0, np.inf, 80.0]], np.float32))
    rgb_ext, rgb = shards.encode_rgb(np.zeros((1, 5, 3), np.uint8), "png")
    got = shards.decode_sample({"__key__": "s/000000", "depth.npy": buf.getvalue(), rgb_ext: rgb,
                                "json": shards.encode_info(np.eye(3), np.eye(4), 5, 1)}).depth_m
    assert got.tolist() == [[2.0, 0.0, 0.0, 0.0, 80.0]]
