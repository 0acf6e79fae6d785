"""The trainer's up-front source check (`training.data.check_sources`) and `skip_bad_frames`:
every kind of broken source is named before training starts; a frame that does not decode is
replaced, counted and logged, and too many of them stop the run."""
import io
import json
import shutil
import tarfile

import pytest
import torch

from data_fixtures import make_dataset
from datagen.shards import ShardFormatError, iter_shard
from training.data import BucketConfig, DataConfig, DataSourceError, SourceConfig, build_train_loader, check_sources
from training.data.reader import BadFrameBudget, BadFrameLimit

SEQS = {f"s-{i}": 5 + i for i in range(4)}  # 5, 6, 7, 8 frames; two sequences per shard


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("check") / "good", SEQS, seqs_per_shard=2, seed=3, H=12, W=16)


def _cfg(*folders, num_views=3, **kw):
    return DataConfig(sources=[SourceConfig(name="src", paths=[str(f) for f in folders], samples_per_epoch=8,
                                            num_views=num_views, max_interval=1)],
                      buckets=BucketConfig(resolutions=[[16, 12]], weights=[1.0], zoom_px=0), **kw)


def _copy(good, dst, shard="train-000000.tar", edit=None):
    """Copy the dataset, rewriting one shard through edit(key, ext) -> bytes | None (None drops
    the member; return the given data to keep it)."""
    shutil.copytree(good, dst)
    if edit is None:
        return dst
    path = dst / "shards" / shard
    samples = list(iter_shard(path))
    with tarfile.open(path, "w") as tar:
        for s in samples:
            for ext, data in s.items():
                if ext.startswith("__"):
                    continue
                data = edit(s["__key__"], ext, data)
                if data is None:
                    continue
                ti = tarfile.TarInfo(f"{s['__key__']}.{ext}")
                ti.size = len(data)
                tar.addfile(ti, io.BytesIO(data))
    return dst


def test_a_good_source_passes_with_its_counts(good):
    report = check_sources(_cfg(good, num_views=6))
    (src,) = report.sources
    # num_views 6: s-0 (5 frames) cannot give a sample
    assert (src.sequences, src.frames, src.shards) == (3, 6 + 7 + 8, 2)
    assert "3 sequences, 21 frames in 2 shards" in report.summary()


def test_each_broken_source_is_named(good, tmp_path):
    cases = []
    d = _copy(good, tmp_path / "no_shard")
    (d / "shards" / "train-000001.tar").unlink()
    cases.append((d, "train-000001.tar"))
    d = _copy(good, tmp_path / "truncated")
    tar = d / "shards" / "train-000001.tar"
    tar.write_bytes(tar.read_bytes()[:700])
    cases.append((d, "train-000001.tar"))
    cases.append((_copy(good, tmp_path / "short", edit=lambda k, e, b: None if k == "s-1/000005" else b),
                  "'s-1' has frames 0..4 in the shard, the manifest says 6"))
    cases.append((_copy(good, tmp_path / "no_depth", edit=lambda k, e, b: None if (k, e) == ("s-0/000002", "depth.npy") else b),
                  "sample 's-0/000002': no depth member"))
    cases.append((_copy(good, tmp_path / "empty", edit=lambda k, e, b: b"" if (k, e) == ("s-1/000003", "rgb.jpg") else b),
                  "sample 's-1/000003': empty rgb.jpg member"))
    cases.append((_copy(good, tmp_path / "undecodable", edit=lambda k, e, b: b"\xff\xd8garbage" if (k, e) == ("s-0/000000", "rgb.jpg") else b),
                  "sample 's-0/000000': rgb does not decode"))
    d = _copy(good, tmp_path / "version")
    (d / "manifest.json").write_text(json.dumps({**json.loads((d / "manifest.json").read_text()), "format_version": 9}))
    cases.append((d, "format_version 9"))
    d = _copy(good, tmp_path / "unlisted", edit=lambda k, e, b: b)
    m = json.loads((d / "manifest.json").read_text())
    m["sequences"][0]["id"] = "s-9"
    (d / "manifest.json").write_text(json.dumps(m))
    cases.append((d, "sequence 's-9' of the manifest is not in this shard"))
    for folder, message in cases:
        with pytest.raises(DataSourceError) as info:
            check_sources(_cfg(good, folder))
        text = str(info.value)
        assert message in text and str(folder) in text and "source 'src'" in text, (folder.name, text)
        assert str(good) + "/" not in text  # the good folder has nothing to report


def test_streamed_local_shards_are_checked_remote_ones_reported(good, tmp_path):
    urls = [str(good / "shards" / "train-00000{0..1}.tar"), "pipe:cat /somewhere/x.tar"]
    cfg = DataConfig(sources=[SourceConfig(name="st", urls=urls, samples_per_epoch=4, num_views=3)])
    (src,) = check_sources(cfg).sources
    assert (src.shards, src.sequences, src.unchecked_urls) == (2, 4, 1)
    cfg.sources[0].urls = [str(tmp_path / "nothere.tar")]
    with pytest.raises(DataSourceError, match="nothere.tar: shard file not found"):
        check_sources(cfg)


def test_skip_bad_frames_replaces_counts_and_stops(good, tmp_path, caplog):
    bad_key = "s-3/000004"
    corrupt = _copy(good, tmp_path / "corrupt", shard="train-000001.tar",
                    edit=lambda k, e, b: b"\xff\xd8garbage" if (k, e) == (bad_key, "rgb.jpg") else b)
    check_sources(_cfg(corrupt))  # the headers are fine: found only when sampled
    # 6 consecutive frames: every draw of s-3 (8 frames: 0-5, 1-6 or 2-7) holds frame 4
    cfg = DataConfig(sources=[SourceConfig(name="src", paths=[str(corrupt)], samples_per_epoch=40, num_views=6,
                                           max_interval=1)],
                     buckets=BucketConfig(resolutions=[[16, 12]], weights=[1.0], zoom_px=0))
    with pytest.raises(ShardFormatError, match=bad_key):
        list(build_train_loader(cfg, batch_size=2))
    cfg.skip_bad_frames, cfg.max_bad_frame_fraction = True, 0.1  # the default 0.001 stops at the second one
    draws = [(sid, fi, n) for b in build_train_loader(cfg, batch_size=2)
             for sid, fi, n in zip(b["sequence_id"], b["frame_indices"].tolist(), b["bad_frames"].tolist())]
    assert len(draws) == 40 and any(sid == "s-3" for sid, _, _ in draws)
    for sid, fi, n in draws:
        assert n == (1 if sid == "s-3" else 0)
        assert len(set(fi)) == 6 and fi == sorted(fi) and (sid != "s-3" or 4 not in fi)
        if sid == "s-3":  # frame 4 replaced by the nearest frame outside the draw (brute force over the draws)
            expected = set()
            for start in (0, 1, 2):
                drawn = set(range(start, start + 6))
                spare = min(set(range(8)) - drawn, key=lambda j: (abs(j - 4), j))
                expected.add(tuple(sorted(drawn - {4} | {spare})))
            assert tuple(fi) in expected, fi
    assert bad_key in caplog.text
    cfg.max_bad_frame_fraction = 0.0
    with pytest.raises(BadFrameLimit, match="max_bad_frame_fraction=0.0"):
        list(build_train_loader(cfg, batch_size=2))


def test_budget_judges_the_share_over_enough_frames():
    budget = BadFrameBudget(0.01)
    for _ in range(10):  # 10 bad frames among the first MIN_FRAMES (1000) are within 1 %
        budget.count_bad("k", ValueError("x"))
    with pytest.raises(BadFrameLimit, match="11 of 11"):
        budget.count_bad("k", ValueError("x"))
    budget = BadFrameBudget(0.01)
    budget.count_good(3000)
    for _ in range(30):  # 30 of 3030: 0.99 %
        budget.count_bad("k", ValueError("x"))
    with pytest.raises(BadFrameLimit, match="31 of 3031"):
        budget.count_bad("k", ValueError("x"))


def _nan_camera(key, name):
    def edit(k, e, b):
        if (k, e) != (key, "json"):
            return b
        info = json.loads(b)
        info[name] = [[float("nan") if (r, c) == (0, 2) else v for c, v in enumerate(row)]
                      for r, row in enumerate(info[name])]
        return json.dumps(info).encode()
    return edit


def test_a_non_finite_camera_is_refused_up_front_or_skipped_as_a_bad_frame(good, tmp_path, caplog):
    """One NaN in a frame's cam2world (or K) used to make its sample's scale NaN and zero every
    target of the batch, trained on with no word: the check names the frame; with
    skip_bad_frames the reader replaces it like a frame that does not decode."""
    for name in ("cam2world", "K"):
        bad_key = "s-3/000004"
        d = _copy(good, tmp_path / f"nan_{name}", shard="train-000001.tar", edit=_nan_camera(bad_key, name))
        with pytest.raises(DataSourceError, match=rf"sample '{bad_key}': non-finite {name}.*skip_bad_frames"):
            check_sources(_cfg(d))
        cfg = DataConfig(sources=[SourceConfig(name="src", paths=[str(d)], samples_per_epoch=12, num_views=6,
                                               max_interval=1)],
                         buckets=BucketConfig(resolutions=[[16, 12]], weights=[1.0], zoom_px=0),
                         skip_bad_frames=True, max_bad_frame_fraction=0.2)
        check_sources(cfg)  # counted and left to the reader
        assert f"have a bad camera (first: frame 4, non-finite {name}" in caplog.text
        batches = list(build_train_loader(cfg, batch_size=2))
        seen = 0
        for b in batches:
            assert torch.isfinite(b["cam2world"]).all() and torch.isfinite(b["K"]).all()
            for sid, fi, n in zip(b["sequence_id"], b["frame_indices"].tolist(), b["bad_frames"].tolist()):
                assert n == (1 if sid == "s-3" else 0) and (sid != "s-3" or 4 not in fi)
                seen += sid == "s-3"
        assert seen > 0
