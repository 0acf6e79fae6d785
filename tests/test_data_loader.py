"""Mixing and the random-access loader: epoch plans, disjointness across ranks and workers,
one resolution per step, the batch contract, and exact resume."""
import itertools

import numpy as np
import pytest
import torch

from data_fixtures import PLANE_D, PLANE_N, make_dataset
from training.data import BucketConfig, DataConfig, JitterConfig, SourceConfig, build_train_loader, index_sources
from training.data.mixing import epoch_plan, rank_batches, source_counts

BUCKETS = BucketConfig(resolutions=[[32, 24], [32, 16], [24, 24]], weights=[2.0, 1.0, 1.0], zoom_px=4)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix")
    a = make_dataset(root / "a", {f"a-{i}": 6 + i for i in range(5)}, seqs_per_shard=2, seed=1, H=30, W=40)
    b = make_dataset(root / "b", {f"b-{i}": 8 for i in range(3)}, seqs_per_shard=3, seed=2, metric=False, H=30, W=40)
    return a, b


def make_cfg(datasets, **kw):
    a, b = datasets
    return DataConfig(sources=[SourceConfig(name="A", paths=[str(a)], samples_per_epoch=13, num_views=3, max_interval=2),
                               SourceConfig(name="B", paths=[str(b)], samples_per_epoch=7, num_views=3, max_interval=3,
                                            unordered_prob=0.5)],
                      buckets=BUCKETS, **kw)


def test_epoch_plan_counts_determinism_and_even_sequence_use(datasets):
    cfg = make_cfg(datasets)
    records = index_sources(cfg)
    plan = epoch_plan(cfg, records, seed=5, epoch=0)
    assert len(plan) == 20 and [d.plan_index for d in plan] == list(range(20))
    assert sum(d.source == 0 for d in plan) == 13 and sum(d.source == 1 for d in plan) == 7
    uses = np.bincount([d.sequence for d in plan if d.source == 0], minlength=5)
    assert uses.max() - uses.min() <= 1  # 13 draws over 5 sequences: 2 or 3 each
    for d in plan:
        assert max(d.frames) < records[d.source][d.sequence].num_frames and len(set(d.frames)) == 3
        if d.source == 0:  # A: ordered only, strides bounded by its own max_interval (2)
            assert all(1 <= b - a <= 2 for a, b in zip(d.frames, d.frames[1:]))
    assert any(list(d.frames) != sorted(d.frames) for d in plan if d.source == 1)  # B: some unordered
    assert plan == epoch_plan(cfg, records, seed=5, epoch=0)
    assert plan != epoch_plan(cfg, records, seed=5, epoch=1) and plan != epoch_plan(cfg, records, seed=6, epoch=0)


def test_weighted_sources_share_the_epoch_by_probability(datasets):
    cfg = make_cfg(datasets, samples_per_epoch=4000)
    cfg.sources[0].samples_per_epoch, cfg.sources[1].samples_per_epoch = 0, 0
    cfg.sources[0].weight, cfg.sources[1].weight = 3.0, 1.0
    counts = source_counts(cfg, np.random.default_rng(0))
    assert sum(counts) == 4000 and abs(counts[0] / 4000 - 0.75) < 0.03
    cfg.samples_per_epoch = 0
    with pytest.raises(ValueError, match="samples_per_epoch is 0"):
        source_counts(cfg, np.random.default_rng(0))


def test_ranks_and_workers_draw_disjoint_samples_covering_the_epoch(datasets):
    cfg = make_cfg(datasets)
    B, world = 2, 2
    seen, sizes = [], {}
    for rank in range(world):
        loader = build_train_loader(cfg, rank=rank, world_size=world, epoch=3, batch_size=B, num_workers=2, seed=11)
        assert len(loader) == 20 // (B * world)
        for batch in loader:
            seen += batch["plan_index"].tolist()
            g = int(batch["batch_index"])
            sizes.setdefault(g, set()).add(tuple(batch["images"].shape[-2:]))
    assert sorted(seen) == list(range(len(loader) * B * world))  # union = plan, no duplicates
    assert all(len(s) == 1 for s in sizes.values())  # both ranks of a step agree on the resolution
    # The plan split itself: each (rank, batch) slice is disjoint from every other.
    records = index_sources(cfg)
    plan = epoch_plan(cfg, records, 11, 3)
    slices = [{d.plan_index for d in bp.draws} for r in range(world) for bp in rank_batches(plan, cfg.buckets, B, r, world, 11, 3)]
    assert sum(len(s) for s in slices) == len(set().union(*slices)) == 20


def test_batch_contract_and_geometry(datasets):
    cfg = make_cfg(datasets)
    loader = build_train_loader(cfg, batch_size=4, num_workers=0, seed=0)
    batch = next(iter(loader))
    Bn, N, _, H, W = batch["images"].shape
    assert (Bn, N) == (4, 3) and [W, H] in BUCKETS.resolutions
    shapes = {"depth": (4, 3, H, W), "valid": (4, 3, H, W), "K": (4, 3, 3, 3), "cam2world": (4, 3, 4, 4),
              "local_points": (4, 3, H, W, 3), "world_points": (4, 3, H, W, 3), "frame_indices": (4, 3)}
    for k, s in shapes.items():
        assert tuple(batch[k].shape) == s, k
    for k in ("images", "depth", "K", "cam2world", "local_points", "world_points"):
        assert batch[k].dtype == torch.float32, k
    assert batch["valid"].dtype == torch.bool and batch["metric"].dtype == torch.bool
    assert batch["metric"].tolist() == [s == "A" for s in batch["source"]]  # B's manifest says not metric
    assert len(batch["sequence_id"]) == 4 and all(sid[0].lower() == src.lower() for sid, src in zip(batch["sequence_id"], batch["source"]))
    v = batch["valid"]
    assert torch.equal(v, batch["depth"] > 0)
    wp = batch["world_points"].double().numpy()
    off_plane = np.abs(wp[v.numpy()] @ PLANE_N - PLANE_D)
    assert off_plane.max() < 0.1 and np.median(off_plane) < 0.01  # nearest-neighbour depth on a 40x30 source
    # world = cam2world @ local for every view
    c2w = batch["cam2world"].double().numpy()
    lp = batch["local_points"].double().numpy()
    recon = np.einsum("bnij,bnhwj->bnhwi", c2w[..., :3, :3], lp) + c2w[:, :, None, None, :3, 3]
    np.testing.assert_allclose(recon[v.numpy()], wp[v.numpy()], atol=1e-4)
    # the intrinsics reproject local points onto their own pixel grid
    K = batch["K"].double().numpy()
    uvz = np.einsum("bnij,bnhwj->bnhwi", K, lp)
    u = uvz[..., 0] / np.where(uvz[..., 2] > 0, uvz[..., 2], 1)
    np.testing.assert_allclose(u[v.numpy()], np.broadcast_to(np.arange(W), u.shape)[v.numpy()], atol=1e-3)
    assert 0 <= float(batch["images"].min()) and float(batch["images"].max()) <= 1


def _collect(loader, n=None):
    return list(itertools.islice(loader, n))  # islice never pulls batch n+1


def _same(a, b):
    return all(torch.equal(a[k], b[k]) for k in ("images", "depth", "world_points", "K", "plan_index")) and a["source"] == b["source"]


@pytest.mark.parametrize("rank,world", [(0, 1), (1, 2)])
def test_resume_after_k_batches_continues_exactly(datasets, rank, world):
    cfg = make_cfg(datasets)
    kw = dict(rank=rank, world_size=world, epoch=2, batch_size=2, num_workers=2, seed=7)
    full = _collect(build_train_loader(cfg, **kw))
    assert len(full) == 20 // (2 * world)
    interrupted = build_train_loader(cfg, **kw)
    k = 2
    head = _collect(interrupted, k)
    assert all(_same(a, b) for a, b in zip(head, full[:k]))
    state = interrupted.state_dict()
    assert state["batches_consumed"] == k and state["epoch"] == 2
    resumed = build_train_loader(cfg, **kw)  # a fresh process would rebuild it like this
    resumed.load_state_dict(state)
    rest = _collect(resumed)
    assert len(rest) == len(full) - k and all(_same(a, b) for a, b in zip(rest, full[k:]))
    assert resumed.state_dict()["batches_consumed"] == len(full)


def test_resume_state_must_match_the_loader(datasets):
    cfg = make_cfg(datasets, jitter=JitterConfig(prob=0.0))
    loader = build_train_loader(cfg, epoch=1, batch_size=2, seed=0)
    state = loader.state_dict()
    other = build_train_loader(cfg, epoch=2, batch_size=2, seed=0)
    with pytest.raises(ValueError, match="epoch=1"):
        other.load_state_dict(state)
    with pytest.raises(ValueError, match="batches_consumed"):
        loader.load_state_dict({**state, "batches_consumed": 99})


def test_mixed_num_views_is_rejected(datasets):
    cfg = make_cfg(datasets)
    cfg.sources[1].num_views = 4
    with pytest.raises(ValueError, match="same num_views"):
        build_train_loader(cfg, batch_size=2)


def test_batches_do_not_depend_on_the_number_of_workers(datasets):
    cfg = make_cfg(datasets)
    kw = dict(rank=0, world_size=1, epoch=0, batch_size=3, seed=2)
    serial = _collect(build_train_loader(cfg, num_workers=0, **kw))
    parallel = _collect(build_train_loader(cfg, num_workers=2, **kw))
    assert len(serial) == len(parallel) == 20 // 3
    assert all(_same(a, b) for a, b in zip(serial, parallel))


def test_url_sources_are_refused_by_the_random_access_loader(datasets):
    cfg = make_cfg(datasets)
    cfg.sources[0].urls = ["pipe:cat x.tar"]
    with pytest.raises(ValueError, match="use build_stream_loader"):
        build_train_loader(cfg, batch_size=2)
