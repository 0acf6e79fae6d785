"""`datagen validate` trusts nothing on disk: a member whose bytes were overwritten inside a
shard (a JPEG libjpeg still decodes, with only a warning on stderr) and a shard that differs
from the size and sha256 recorded when it was written both fail, naming the shard, the sample
and the member or the digest."""
import io
import json
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest

from data_fixtures import make_frames
from datagen.shards import file_digest, shard_name, write_manifest, write_shard
from datagen.validate import validate_dataset

REPO = Path(__file__).resolve().parents[1]


def build(root: Path, rgb_format: str = "jpg", digests: bool = False) -> Path:
    """Two 3-frame sequences in one shard (rgb as `rgb_format`, depth as float npy)."""
    rng = np.random.default_rng(0)
    name = shard_name("train", 0)
    chunk = [(sid, make_frames(3, rng)) for sid in ("s-0", "s-1")]
    write_shard(root / "shards" / name, chunk, rgb_format=rgb_format, depth_format="npy")
    manifest = {"seed": 0, "source": {"backend": "test"},
                "sequences": [{"id": sid, "shard": name, "num_frames": 3} for sid, _ in chunk]}
    if digests:
        size, sha = file_digest(root / "shards" / name)
        manifest["shard_digests"] = {name: {"bytes": size, "sha256": sha}}
    write_manifest(root, manifest)
    return root / "shards" / name


def overwrite_member(shard: Path, member: str, data: bytes, at: float = 0.5) -> None:
    """Overwrite bytes inside one member of a tar in place (same size: the tar still reads)."""
    with tarfile.open(shard) as tar:
        info = tar.getmember(member)
    with open(shard, "r+b") as f:
        f.seek(info.offset_data + int(info.size * at))
        f.write(data)


def validate_cli(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "datagen", "validate", str(root), "--quiet"], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("rgb_format,decoder_says", [("jpg", "Corrupt JPEG data"), ("png", "libpng")])
def test_overwritten_image_bytes_fail_naming_shard_sample_and_member(tmp_path, rgb_format, decoder_says):
    shard = build(tmp_path / "ds", rgb_format)
    assert validate_dataset(tmp_path / "ds") == []
    overwrite_member(shard, f"s-1/000001.rgb.{rgb_format}", b"\x00" * 16)
    r = validate_cli(tmp_path / "ds")
    assert r.returncode == 1, r.stderr
    (line,) = [ln for ln in r.stderr.splitlines() if ln.startswith("FAIL")]
    assert str(shard) in line and "sample 's-1/000001'" in line and f"member rgb.{rgb_format}" in line, line
    assert decoder_says in line, line
    assert "Traceback" not in r.stderr


def test_a_shard_that_differs_from_its_recorded_digest_fails(tmp_path):
    shard = build(tmp_path / "ds", digests=True)
    assert validate_dataset(tmp_path / "ds") == []
    # one flipped byte in float depth: every member still decodes, only the sha256 can tell
    with tarfile.open(shard) as tar:
        info = tar.getmember("s-0/000002.depth.npy")
        depth = np.load(io.BytesIO(tar.extractfile(info).read()))
    flipped = depth.copy()
    flipped[5, 5] = depth[5, 5] * 1.5
    buf = io.BytesIO()
    np.save(buf, flipped)
    assert len(buf.getvalue()) == info.size
    overwrite_member(shard, "s-0/000002.depth.npy", buf.getvalue(), at=0.0)
    problems = validate_dataset(tmp_path / "ds")
    assert problems == [f"{shard}: sha256 differs from the one recorded when it was written (corrupt) "
                        "(the manifest's shard_digests)"], problems
    # a copy cut at a member boundary: still a readable tar, one sequence a frame short
    build(tmp_path / "cut", digests=True)
    cut = tmp_path / "cut" / "shards" / shard.name
    with tarfile.open(cut) as tar:
        end = tar.getmember("s-1/000002.rgb.jpg").offset
    size = cut.stat().st_size
    cut.write_bytes(cut.read_bytes()[:end])
    r = validate_cli(tmp_path / "cut")
    assert r.returncode == 1
    assert f"FAIL {cut}: {end} bytes, {size} were written (truncated or overwritten)" in r.stderr, r.stderr
    assert "'s-1' has 2 frames, the manifest says 3" in r.stderr
