"""The reader: manifest index, random access by tar member offsets, and the webdataset streaming
stages (tested through a `pipe:cat` URL, the form object-storage shards take)."""
import numpy as np
import pytest
import webdataset as wds

from data_fixtures import PLANE_D, PLANE_N, make_dataset
from datagen.shards import ShardFormatError, decode_sample, iter_shard, shard_paths
from training.data.config import BucketConfig, DataConfig, SourceConfig
from training.data.loader import build_stream_loader
from training.data.reader import (ShardReader, decode_view_sets, group_sequences, index_source, index_tar,
                                  sample_view_sets)

SEQS = {"room_a-000": 14, "room_b-001": 9, "room_c-002": 20, "tiny-003": 3}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("ds") / "synthetic", SEQS, seqs_per_shard=2, metric=False)


def test_index_source_reads_manifest_and_drops_short_sequences(dataset, caplog):
    recs = index_source(SourceConfig(name="syn", paths=[str(dataset)], num_views=4))
    assert [(r.sequence_id, r.num_frames) for r in recs] == [(k, v) for k, v in SEQS.items() if v >= 4]
    assert all(r.metric is False and r.source == "syn" for r in recs)  # manifest's source.metric
    assert "shorter than num_views" in caplog.text
    recs = index_source(SourceConfig(name="syn", paths=[str(dataset)], num_views=4, metric=True))
    assert all(r.metric for r in recs)  # the config overrides the manifest
    with pytest.raises(ValueError, match="no sequence with at least 50"):
        index_source(SourceConfig(name="syn", paths=[str(dataset)], num_views=50))


def test_missing_shard_is_named(tmp_path):
    ds = make_dataset(tmp_path / "d", {"a-0": 4}, seqs_per_shard=1)
    (ds / "shards" / "train-000000.tar").unlink()
    with pytest.raises(ShardFormatError, match="train-000000.tar, which does not exist"):
        index_source(SourceConfig(name="x", paths=[str(ds)], num_views=2))


def test_random_access_equals_sequential_decode(dataset):
    # Independent path: every frame decoded in stored order by datagen.shards.iter_shard.
    expected = {}
    for shard in shard_paths(dataset):
        for s in iter_shard(shard):
            f = decode_sample(s)
            expected[(f.sequence_id, f.frame_index)] = f
    reader = ShardReader()
    for rec in index_source(SourceConfig(name="syn", paths=[str(dataset)], num_views=4)):
        frames = reader.read_frames(rec.shard, rec.sequence_id, [rec.num_frames - 1, 0, 3])
        for f, i in zip(frames, [rec.num_frames - 1, 0, 3]):
            e = expected[(rec.sequence_id, i)]
            assert (f.sequence_id, f.frame_index) == (rec.sequence_id, i)
            assert np.array_equal(f.rgb, e.rgb) and np.array_equal(f.depth_m, e.depth_m)
            assert np.array_equal(f.cam2world, e.cam2world) and np.array_equal(f.K, e.K)
    with pytest.raises(ShardFormatError, match="no sample 'room_a-000/000099'"):
        reader.read_frames(rec.shard, "room_a-000", [99])
    idx = index_tar(shard_paths(dataset)[0])
    assert set(idx) == {"room_a-000", "room_b-001"}
    assert idx["room_a-000"].exts == ("depth.npy", "json", "rgb.jpg") and idx["room_a-000"].offsets.shape == (14, 3, 2)


def test_streaming_stages_over_pipe_url_regroup_sequences(dataset):
    urls = [f"pipe:cat {p}" for p in shard_paths(dataset)]
    seqs = list(wds.DataPipeline(wds.SimpleShardList(urls), wds.tarfile_to_samples(), group_sequences()))
    assert [(s["sequence_id"], len(s["frames"])) for s in seqs] == list(SEQS.items())
    assert all(s["__url__"].startswith("pipe:cat ") for s in seqs)
    rngf = lambda: np.random.default_rng(0)  # noqa: E731
    view_sets = list(wds.DataPipeline(wds.SimpleShardList(urls), wds.tarfile_to_samples(), group_sequences(),
                                      sample_view_sets(4, 3, 0.0, 2, 3, rngf), decode_view_sets()))
    # 3 usable sequences x 3 draws each; tiny-003 (3 frames) cannot give 4 views.
    assert sorted(v["sequence_id"] for v in view_sets) == sorted(["room_a-000", "room_b-001", "room_c-002"] * 3)
    reader = ShardReader()
    recs = {r.sequence_id: r for r in index_source(SourceConfig(name="syn", paths=[str(dataset)], num_views=4))}
    for vs in view_sets:
        fi = vs["frame_indices"]
        assert np.all(np.diff(fi) >= 1) and np.all(np.diff(fi) <= 3)
        assert [f.frame_index for f in vs["frames"]] == fi
        ref = reader.read_frames(recs[vs["sequence_id"]].shard, vs["sequence_id"], fi)
        assert all(np.array_equal(a.rgb, b.rgb) for a, b in zip(vs["frames"], ref))


def test_frames_out_of_order_are_rejected():
    samples = [{"__key__": "s-0/000000", "__url__": "u"}, {"__key__": "s-0/000002", "__url__": "u"}]
    with pytest.raises(ShardFormatError, match="stored in order"):
        list(group_sequences()(iter(samples)))


def test_stream_loader_batches_from_pipe_urls(dataset):
    cfg = DataConfig(
        sources=[SourceConfig(name="syn", urls=[f"pipe:cat {p}" for p in shard_paths(dataset)], samples_per_epoch=8,
                              num_views=4, max_interval=3, stream_buffer_sequences=2, stream_draws_per_sequence=2)],
        buckets=BucketConfig(resolutions=[[32, 24], [32, 16]], weights=[1.0, 1.0], zoom_px=4))
    batches = list(build_stream_loader(cfg, batch_size=2, num_workers=0, seed=3))
    assert len(batches) == 4
    sizes = set()
    for b in batches:
        B, N, C, H, W = b["images"].shape
        assert (B, N, C) == (2, 4, 3) and [W, H] in cfg.buckets.resolutions
        sizes.add((W, H))
        assert b["world_points"].shape == (2, 4, H, W, 3) and b["valid"].dtype.is_floating_point is False
        wp = b["world_points"][b["valid"]].double().numpy()
        assert np.abs(wp @ PLANE_N - PLANE_D).max() < 0.05  # depth resampled, geometry intact
        assert b["metric"].tolist() == [True, True]  # a URL source without a flag is metric
        assert all(s == "syn" for s in b["source"])


def test_stream_loader_splits_shards_across_ranks_and_workers(tmp_path):
    # 8 sequences, 2 per shard: 4 shards for 2 ranks x 2 workers, one shard each.
    ds = make_dataset(tmp_path / "s", {f"q-{i}": 5 for i in range(8)}, seqs_per_shard=2, H=24, W=32)
    shard_of = {f"q-{i}": i // 2 for i in range(8)}
    urls = [f"pipe:cat {p}" for p in shard_paths(ds)]
    cfg = DataConfig(sources=[SourceConfig(name="s", urls=urls, samples_per_epoch=16, num_views=3, max_interval=2,
                                           stream_buffer_sequences=1)],
                     buckets=BucketConfig(resolutions=[[16, 16]], weights=[1.0], zoom_px=0))
    seen = {}
    for rank in range(2):
        batches = list(build_stream_loader(cfg, rank=rank, world_size=2, batch_size=2, num_workers=2, seed=1, epoch=4))
        assert len(batches) == 16 // (2 * 2)
        for b in batches:
            worker = int(b["batch_index"]) % 2  # worker w makes batches w, w + 2, ...
            seen.setdefault((rank, worker), set()).update(shard_of[s] for s in b["sequence_id"])
    assert len(seen) == 4 and all(len(v) == 1 for v in seen.values())  # one shard per (rank, worker)
    assert set().union(*seen.values()) == {0, 1, 2, 3}  # disjoint and covering


def test_unreadable_shard_is_named_and_a_rewritten_shard_is_reindexed(tmp_path):
    from training.data.reader import shard_index

    bad = tmp_path / "bad.tar"
    bad.write_bytes(b"not a tar file at all" * 40)
    with pytest.raises(ShardFormatError, match="bad.tar: not a readable tar shard"):
        ShardReader().read_raw(str(bad), "x", [0])
    ds = make_dataset(tmp_path / "r", {"a-0": 3}, seqs_per_shard=1, seed=0)
    shard = shard_paths(ds)[0]
    assert shard_index(shard)["a-0"].offsets.shape[0] == 3
    make_dataset(tmp_path / "r", {"a-0": 5}, seqs_per_shard=1, seed=1)  # same path, new content
    assert shard_index(shard)["a-0"].offsets.shape[0] == 5
    assert ShardReader().read_frames(str(shard), "a-0", [4])[0].frame_index == 4


def test_stream_loader_over_folders_takes_the_manifest_metric_flag(dataset):
    cfg = DataConfig(sources=[SourceConfig(name="syn", paths=[str(dataset)], samples_per_epoch=2, num_views=4)],
                     buckets=BucketConfig(resolutions=[[16, 16]], weights=[1.0], zoom_px=0))
    (batch,) = list(build_stream_loader(cfg, batch_size=2))
    assert batch["metric"].tolist() == [False, False]  # the fixture's manifest says source.metric = false


def test_stream_loader_mixes_fixed_and_weighted_sources(tmp_path):
    # One source with a fixed count and one with a weight share of data.samples_per_epoch: both
    # must be streamed, and the epoch counts both (as the random-access plan does).
    a = make_dataset(tmp_path / "a", {f"a-{i}": 5 for i in range(2)}, seqs_per_shard=1, H=16, W=16)
    b = make_dataset(tmp_path / "b", {f"b-{i}": 5 for i in range(2)}, seqs_per_shard=1, H=16, W=16)
    cfg = DataConfig(
        sources=[SourceConfig(name="fixed", urls=[f"pipe:cat {p}" for p in shard_paths(a)], samples_per_epoch=8, num_views=3),
                 SourceConfig(name="weighted", urls=[f"pipe:cat {p}" for p in shard_paths(b)], weight=1.0, num_views=3)],
        samples_per_epoch=8, buckets=BucketConfig(resolutions=[[16, 16]], weights=[1.0], zoom_px=0))
    batches = list(build_stream_loader(cfg, batch_size=2, num_workers=0, seed=5))
    assert len(batches) == (8 + 8) // 2
    sources = [s for bt in batches for s in bt["source"]]
    assert sources.count("weighted") >= 2 and sources.count("fixed") >= 2
