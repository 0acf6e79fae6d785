"""training.data.convert and `datagen merge` trust nothing on disk: a finished shard that was
truncated or corrupted since is converted again on a rerun (its record holds size and sha256,
as generate's do), merge never rewrites the manifest of a converted dataset with a shard or
sequence missing, and convert refuses a folder holding another producer's dataset."""
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from convert_fixtures import check_round_trip
from data_fixtures import make_dataset
from test_convert_generic import build_folder
from test_convert_layouts import build_scannet
from training.data.convert import ConvertError, convert_dataset

REPO = Path(__file__).resolve().parents[1]
TINY = 1e-6  # MB: every sequence gets its own shard


def tars(out: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted((out / "shards").glob("*.tar"))}


def run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=120)


def test_rerun_converts_a_truncated_or_corrupt_shard_again(tmp_path):
    exp = build_scannet(tmp_path / "src", np.random.default_rng(40))
    convert_dataset("scannet", tmp_path / "src", tmp_path / "out", shard_size_mb=TINY)
    clean = tars(tmp_path / "out")
    assert sorted(clean) == ["train-000000.tar", "train-000001.tar"]
    a, b = (tmp_path / "out" / "shards" / n for n in sorted(clean))
    a.write_bytes(a.read_bytes()[: a.stat().st_size // 2])  # truncated
    data = bytearray(b.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte, same size
    b.write_bytes(bytes(data))
    convert_dataset("scannet", tmp_path / "src", tmp_path / "out", shard_size_mb=TINY)
    assert tars(tmp_path / "out") == clean
    check_round_trip(tmp_path / "out", exp)
    # the record holds what the file must be: an independent sha256 of the tar
    rec = json.loads((tmp_path / "out" / "convert" / "train-000001.json").read_text())
    assert (rec["shard_bytes"], rec["shard_sha256"]) == (len(clean[b.name]), hashlib.sha256(clean[b.name]).hexdigest())


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["deleted", "truncated", "record_deleted"])
def test_merge_never_rewrites_a_finished_manifest_with_something_missing(tmp_path, damage):
    build_scannet(tmp_path / "src", np.random.default_rng(41))
    out = tmp_path / "out"
    convert_dataset("scannet", tmp_path / "src", out, shard_size_mb=TINY)
    manifest = (out / "manifest.json").read_bytes()
    assert json.loads(manifest)["complete"] is True
    shard = out / "shards" / "train-000001.tar"
    if damage == "deleted":
        shard.unlink()
    elif damage == "truncated":
        shard.write_bytes(shard.read_bytes()[:-1024])
    else:
        (out / "convert" / "train-000001.json").unlink()
    r = run("-m", "datagen", "merge", str(out))
    assert r.returncode == 1, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.stderr, r.stderr
    if damage == "record_deleted":
        assert "scannet-scene0001_00" in lines[0] and "no finished record" in lines[0], lines[0]
    else:
        assert "shards/train-000001.tar (scannet-scene0001_00)" in lines[0], lines[0]
        assert ("missing" if damage == "deleted" else "truncated") in lines[0], lines[0]
    assert (out / "manifest.json").read_bytes() == manifest  # left as it was
    # an intact dataset merges (exit 0) without writing anything
    clean = tmp_path / "clean"
    convert_dataset("scannet", tmp_path / "src", clean, shard_size_mb=TINY)
    before = (clean / "manifest.json").stat().st_mtime_ns
    assert run("-m", "datagen", "merge", str(clean)).returncode == 0
    assert (clean / "manifest.json").stat().st_mtime_ns == before


def test_convert_refuses_a_folder_holding_another_dataset(tmp_path):
    build_folder(tmp_path / "src", np.random.default_rng(42))
    foreign = make_dataset(tmp_path / "foreign", {"s-0": 2})  # a manifest.json of no known producer
    generated = make_dataset(tmp_path / "generated", {"s-0": 2})
    (generated / "run.json").write_text(json.dumps({"config_hash": "x", "generator_version": "0"}))
    for folder, what in ((foreign, "another producer"), (generated, "datagen generate")):
        before = {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}
        with pytest.raises(ConvertError, match="choose a new folder") as err:
            convert_dataset("folder", tmp_path / "src", folder)
        assert str(folder) in str(err.value) and what in str(err.value), err.value
        assert {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()} == before
    r = run("-m", "training.data.convert", "--dataset", "folder", "--root", str(tmp_path / "src"), "--out", str(foreign))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and str(foreign) in lines[0] and "manifest.json" in lines[0], r.stderr
    # its own folder is a resume, not a refusal
    convert_dataset("folder", tmp_path / "src", tmp_path / "own")
    convert_dataset("folder", tmp_path / "src", tmp_path / "own")


def test_a_corrupt_source_jpeg_is_a_bad_frame_not_copied_through(tmp_path):
    from datagen.validate import validate_dataset

    exp = build_folder(tmp_path / "src", np.random.default_rng(44))
    jpg = tmp_path / "src" / "a" / "rgb" / "2.jpg"
    data = bytearray(jpg.read_bytes())
    data[len(data) // 2: len(data) // 2 + 16] = bytes(16)  # libjpeg decodes it, with a warning
    jpg.write_bytes(bytes(data))
    m = convert_dataset("folder", tmp_path / "src", tmp_path / "out")
    entry = [s for s in m["sequences"] if s["id"] == "folder-a"][0]
    assert entry["bad_frames"] == {"missing_file": 1, "unreadable_image": 1}
    assert ["2", "unreadable_image"] in entry["bad_frame_examples"]
    exp.sequences["folder-a"] = [f for f in exp.sequences["folder-a"] if f["name"] != "2"]
    exp.bad["folder-a"] = {"missing_file": 1, "unreadable_image": 1}
    check_round_trip(tmp_path / "out", exp)
    assert validate_dataset(tmp_path / "out") == []
