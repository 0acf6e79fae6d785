"""The converter driver: resume (a rerun writes nothing; an interrupted run leaves no visible
partial shard and finishes to the same bytes as a clean run), deterministic shard planning
with whole sequences, parallel workers equal to serial, the CLI, and errors that name files."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from convert_fixtures import check_round_trip, manifest_sequences, read_back
from test_convert_generic import build_folder, build_tum
from test_convert_layouts import build_scannet
from training.data.convert import ConvertError, convert_dataset
from training.data.convert.base import SequenceSpec, plan_shards
from training.data.convert.scannet import ScanNetConverter

REPO = Path(__file__).resolve().parents[1]
TINY = 1e-6  # MB: every sequence gets its own shard


def file_state(out: Path) -> dict:
    return {p.relative_to(out).as_posix(): (p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(list((out / "shards").glob("*")) + list((out / "convert").glob("*")))}


def test_rerun_writes_nothing_and_keeps_the_manifest(tmp_path):
    exp = build_scannet(tmp_path / "src", np.random.default_rng(20))
    convert_dataset("scannet", tmp_path / "src", tmp_path / "out", shard_size_mb=TINY)
    first = file_state(tmp_path / "out")
    m1 = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert sorted(k for k in first if k.endswith(".tar")) == ["shards/train-000000.tar", "shards/train-000001.tar"]
    convert_dataset("scannet", tmp_path / "src", tmp_path / "out", shard_size_mb=TINY)
    assert file_state(tmp_path / "out") == first
    m2 = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert m2["sequences"] == m1["sequences"] and m2["skipped"] == m1["skipped"]
    check_round_trip(tmp_path / "out", exp)


def test_interrupted_run_resumes_to_the_clean_result(tmp_path, monkeypatch):
    build_scannet(tmp_path / "src", np.random.default_rng(21))
    convert_dataset("scannet", tmp_path / "src", tmp_path / "clean", shard_size_mb=TINY)
    calls = {"n": 0}
    real = ScanNetConverter.load_frame

    def dying(self, ref, i):
        calls["n"] += 1
        if calls["n"] == 6:  # inside the second sequence (second shard)
            raise KeyboardInterrupt
        return real(self, ref, i)

    monkeypatch.setattr(ScanNetConverter, "load_frame", dying)
    with pytest.raises(KeyboardInterrupt):
        convert_dataset("scannet", tmp_path / "src", tmp_path / "out", shard_size_mb=TINY)
    out = tmp_path / "out"
    assert [p.name for p in (out / "shards").iterdir()] == ["train-000000.tar"]  # no partial or temp file
    assert not (out / "manifest.json").exists()
    done = file_state(out)["shards/train-000000.tar"]
    monkeypatch.setattr(ScanNetConverter, "load_frame", real)
    convert_dataset("scannet", tmp_path / "src", out, shard_size_mb=TINY)
    state, clean = file_state(out), file_state(tmp_path / "clean")
    assert state["shards/train-000000.tar"] == done  # kept, not rewritten
    assert {k: v[1] for k, v in state.items() if k.endswith(".tar")} == {k: v[1] for k, v in clean.items() if k.endswith(".tar")}
    assert manifest_sequences(out) == manifest_sequences(tmp_path / "clean")


def test_changed_options_rebuild_the_shards(tmp_path):
    build_folder(tmp_path / "src", np.random.default_rng(22))
    convert_dataset("folder", tmp_path / "src", tmp_path / "out")
    before = file_state(tmp_path / "out")
    m = convert_dataset("folder", tmp_path / "src", tmp_path / "out", non_metric=True)
    assert m["metric"] is False
    after = file_state(tmp_path / "out")
    assert after["shards/train-000000.tar"][0] != before["shards/train-000000.tar"][0]


def test_plan_keeps_sequences_whole_and_in_order():
    mb = 1024 * 1024
    specs = [SequenceSpec(f"s{i}", f"s{i}", int(size * mb)) for i, size in enumerate([3, 3, 3, 10, 1])]
    plan = plan_shards(specs, 6)
    assert [[s.sequence_id for s in g] for g in plan] == [["s0", "s1"], ["s2"], ["s3"], ["s4"]]
    assert plan_shards(specs, 6) == plan
    assert [[s.sequence_id for s in g] for g in plan_shards(specs, 100)] == [["s0", "s1", "s2", "s3", "s4"]]
    with pytest.raises(ConvertError):
        plan_shards(specs, 0)


def test_sequences_never_split_across_shards(tmp_path):
    build_scannet(tmp_path / "src", np.random.default_rng(23))
    for size, n_shards in ((TINY, 2), (512, 1)):
        out = tmp_path / f"out{n_shards}"
        m = convert_dataset("scannet", tmp_path / "src", out, shard_size_mb=size)
        assert m["totals"]["shards"] == n_shards
        _, seqs = read_back(out)
        for entry in m["sequences"]:
            urls = {Path(sample["__url__"]).name for sample, _ in seqs[entry["id"]]}
            assert urls == {entry["shard"]}


def test_parallel_workers_match_serial(tmp_path):
    build_scannet(tmp_path / "src", np.random.default_rng(24))
    convert_dataset("scannet", tmp_path / "src", tmp_path / "serial", shard_size_mb=TINY)
    convert_dataset("scannet", tmp_path / "src", tmp_path / "par", shard_size_mb=TINY, workers=2)
    bytes_of = lambda out: {k: v[1] for k, v in file_state(out).items() if k.endswith(".tar")}
    assert bytes_of(tmp_path / "par") == bytes_of(tmp_path / "serial")
    assert manifest_sequences(tmp_path / "par") == manifest_sequences(tmp_path / "serial")


def test_limit_scenes(tmp_path):
    build_scannet(tmp_path / "src", np.random.default_rng(25))
    m = convert_dataset("scannet", tmp_path / "src", tmp_path / "out", limit_scenes=1)
    assert [s["id"] for s in m["sequences"]] == ["scannet-scene0000_00"]


@pytest.mark.slow
def test_cli(tmp_path):
    exp = build_tum(tmp_path / "src", np.random.default_rng(26))
    cmd = [sys.executable, "-m", "training.data.convert", "--dataset", "tum", "--root", str(tmp_path / "src"),
           "--out", str(tmp_path / "out"), "--shard-size-mb", "0.000001", "--max-dt", "0.02", "--quiet"]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    check_round_trip(tmp_path / "out", exp)
    opts = json.loads((tmp_path / "out" / "convert_options.json").read_text())
    assert opts["dataset"] == "tum" and opts["max_dt"] == 0.02 and opts["shard_size_mb"] == 1e-6
    res = subprocess.run([sys.executable, "-m", "training.data.convert", "--dataset", "tum", "--help"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "--intrinsics" in res.stdout and "--max-dt" in res.stdout
    res = subprocess.run([sys.executable, "-m", "training.data.convert", "--dataset", "scannet", "--root",
                          str(tmp_path / "nowhere"), "--out", str(tmp_path / "o2")], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2 and str(tmp_path / "nowhere") in res.stderr


def test_errors_name_the_file(tmp_path):
    with pytest.raises(ConvertError, match="unknown dataset"):
        convert_dataset("kitti", tmp_path, tmp_path / "out")
    with pytest.raises(ConvertError, match="scans_train"):
        convert_dataset("scannet", tmp_path, tmp_path / "out")
    with pytest.raises(ConvertError, match="all_metadata.npz"):
        convert_dataset("arkitscenes", tmp_path, tmp_path / "out")
    build_folder(tmp_path / "src", np.random.default_rng(27))
    (tmp_path / "src" / "a" / "poses.txt").write_text("1 0 0 0\n")
    m = convert_dataset("folder", tmp_path / "src", tmp_path / "out")
    reason = [s for s in m["skipped"] if s["sequence_id"] == "folder-a"][0]["reason"]
    assert "poses.txt" in reason and "line 1" in reason
    assert [s["id"] for s in m["sequences"]] == ["folder-b"]
