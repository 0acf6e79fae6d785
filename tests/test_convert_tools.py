"""The dataset tools (`datagen validate`, `inspect`, `merge`) on every converter's output, and the
one manifest schema: every writer's manifest reads back through `datagen.manifest`, older
versions are upgraded, and `merge` rebuilds a converted dataset's manifest from its records."""
import json
import shutil

import numpy as np
import pytest

import test_convert_generic as generic
import test_convert_layouts as layouts
from datagen import manifest as manifest_mod
from datagen.cli import main as datagen_main
from datagen.inspect import inspect_dataset
from datagen.shards import ShardFormatError, read_manifest
from datagen.validate import validate_dataset
from training.data.convert import convert_dataset

BUILDERS = {
    "scannet": layouts.build_scannet, "arkitscenes": layouts.build_arkit, "scannetpp": layouts.build_scannetpp,
    "hm3d_authors": layouts.build_hm3d, "hypersim": layouts.build_hypersim, "mvs_synth": layouts.build_mvs_synth,
    "megadepth": layouts.build_megadepth, "blendedmvs": layouts.build_blendedmvs, "folder": generic.build_folder,
    "tum": generic.build_tum,
}
NEEDS_EXR = {"megadepth", "blendedmvs", "hypersim", "mvs_synth"}
OPTIONS = {"tum": {"max_dt": 0.02}}


def _without_time(m: dict) -> dict:
    return {k: v for k, v in m.items() if k != "written_at"}


@pytest.mark.slow
@pytest.mark.parametrize("dataset", sorted(BUILDERS))
def test_validate_inspect_merge_on_converted_data(tmp_path, dataset):
    if dataset in NEEDS_EXR:
        pytest.importorskip("OpenEXR", reason="the openexr package writes the EXR fixture")
    exp = BUILDERS[dataset](tmp_path / "src", np.random.default_rng(40))
    out = tmp_path / "out"
    convert_dataset(dataset, tmp_path / "src", out, shard_size_mb=1e-6, **OPTIONS.get(dataset, {}))
    manifest = read_manifest(out)
    assert manifest["format_version"] == manifest_mod.FORMAT_VERSION
    assert manifest["generator"] == {"name": "training.data.convert", "dataset": dataset, "version": "1"}
    assert sorted(s["id"] for s in manifest["sequences"]) == sorted(exp.sequences)
    for s in manifest["skipped"]:
        assert set(s) == {"scene_id", "sequence_id", "reason", "retried"} and s["reason"]
    assert manifest["complete"] is True
    # the content hash ignores where the data is written and how many processes wrote it
    other = tmp_path / "other"
    convert_dataset(dataset, tmp_path / "src", other, workers=2, **OPTIONS.get(dataset, {}))
    assert read_manifest(other)["config_hash"] == manifest["config_hash"]

    assert validate_dataset(out) == []
    pictures = tmp_path / "pictures"
    inspect_dataset(out, out_dir=pictures)
    summary = (pictures / "summary.txt").read_text()
    assert f"sequences: {len(exp.sequences)}, frames: {manifest['totals']['frames']}" in summary
    assert f"skipped: {len(manifest['skipped'])} sequence(s)" in summary
    assert len(list(pictures.glob("contact_*.png"))) == len(exp.sequences)

    # merge rebuilds the same manifest from the header and the done-records
    before = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").unlink()
    assert datagen_main(["merge", str(out)]) == 0
    assert _without_time(json.loads((out / "manifest.json").read_text())) == _without_time(before)


def test_merge_of_an_interrupted_conversion_lists_the_finished_shards(tmp_path):
    layouts.build_scannet(tmp_path / "src", np.random.default_rng(41))
    out = tmp_path / "out"
    full = convert_dataset("scannet", tmp_path / "src", out, shard_size_mb=1e-6)
    assert full["totals"]["shards"] == 2
    # as if killed after the first shard: the second shard's tar and record are gone
    (out / "shards" / "train-000001.tar").unlink()
    (out / "convert" / "train-000001.json").unlink()
    (out / "manifest.json").unlink()
    assert datagen_main(["merge", str(out)]) == 0
    m = read_manifest(out)
    assert m["complete"] is False and [s["id"] for s in m["sequences"]] == [full["sequences"][0]["id"]]
    assert validate_dataset(out) == []


def test_version_1_manifests_are_upgraded(tmp_path):
    """Both version-1 dialects (the generator's grouped skips, the converter's string generator)."""
    seq = {"id": "a", "scene_id": "s", "shard": "train-000000.tar", "num_frames": 3, "path_length_m": 4.5}
    gen_v1 = {"format_version": 1, "generator": {"name": "datagen", "version": "0.1"}, "config": {}, "config_hash": "h",
              "sequences": [seq], "skipped": [{"scene_id": "t", "sequences": ["t_000", "t_001"], "reason": "no path"}],
              "errors": [{"sequence": "u_000", "reason": "boom"}], "totals": {"sequences": 99}}
    (tmp_path / "manifest.json").write_text(json.dumps(gen_v1))
    m = read_manifest(tmp_path)
    assert m["format_version"] == 2 and m["totals"] == {"sequences": 1, "frames": 3, "shards": 1}
    assert m["sequences"] == [seq]
    assert m["skipped"] == [{"scene_id": "t", "sequence_id": f"t_00{i}", "reason": "no path", "retried": False}
                            for i in range(2)]
    assert m["errors"] == [{"sequence_id": "u_000", "reason": "boom"}]
    conv_v1 = {"format_version": 1, "generator": "training.data.convert (tum) v1", "sequences": [seq],
               "skipped": [{"scene_id": "x", "sequence_id": "tum-x", "reason": "bad"}], "bad_frame_counts": {"missing_file": 2}}
    (tmp_path / "manifest.json").write_text(json.dumps(conv_v1))
    m = read_manifest(tmp_path)
    assert m["generator"] == {"name": "training.data.convert", "dataset": "tum", "version": "1"}
    assert m["skipped"] == [{"scene_id": "x", "sequence_id": "tum-x", "reason": "bad", "retried": False}]
    assert m["bad_frame_counts"] == {"missing_file": 2}  # fields outside the schema are kept


def test_reader_refuses_what_it_cannot_read(tmp_path):
    for text, match in ((json.dumps({"format_version": 3, "sequences": []}), "format_version 3"),
                        (json.dumps({"sequences": []}), "no format_version"),
                        (json.dumps({"format_version": 2, "sequences": [{"id": "a"}]}), r"sequences\[0\] lacks"),
                        (json.dumps({"format_version": 2, "sequences": [], "skipped": [{"scene_id": "a"}]}), "reason"),
                        ("[1, 2]", "not an object")):
        (tmp_path / "manifest.json").write_text(text)
        with pytest.raises(ShardFormatError, match=match) as info:
            read_manifest(tmp_path)
        assert "manifest.json" in str(info.value)
    (tmp_path / "manifest.json").write_bytes(json.dumps({"format_version": 2}).encode("utf-16"))
    with pytest.raises(ShardFormatError, match="not UTF-8"):
        read_manifest(tmp_path)


def test_an_unchanged_manifest_is_not_rewritten(tmp_path):
    src = tmp_path / "src"
    generic.build_folder(src, np.random.default_rng(42))
    convert_dataset("folder", src, tmp_path / "out")
    path = tmp_path / "out" / "manifest.json"
    stamp = path.stat().st_mtime_ns
    assert datagen_main(["merge", str(tmp_path / "out")]) == 0
    assert path.stat().st_mtime_ns == stamp
    shutil.rmtree(src / "b")  # a different content: rewritten
    convert_dataset("folder", src, tmp_path / "out")
    assert path.stat().st_mtime_ns != stamp


@pytest.mark.slow
def test_a_finished_dataset_is_only_read(tmp_path):
    """What read-only storage needs: a conversion rerun, merge, validate, inspect with --out
    elsewhere, the source check and a training epoch change no file of the dataset."""
    from training.data import BucketConfig, DataConfig, SourceConfig, build_train_loader, check_sources

    generic.build_folder(tmp_path / "src", np.random.default_rng(43))
    out = tmp_path / "out"
    convert_dataset("folder", tmp_path / "src", out)
    state = lambda: {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in sorted(out.rglob("*"))}
    before = state()
    convert_dataset("folder", tmp_path / "src", out)
    assert datagen_main(["merge", str(out)]) == 0
    assert validate_dataset(out) == []
    inspect_dataset(out, out_dir=tmp_path / "pictures")
    cfg = DataConfig(sources=[SourceConfig(name="f", paths=[str(out)], samples_per_epoch=4, num_views=2)],
                     buckets=BucketConfig(resolutions=[[16, 12]], weights=[1.0], zoom_px=0))
    check_sources(cfg)
    assert len(list(build_train_loader(cfg, batch_size=2))) == 2
    assert state() == before
