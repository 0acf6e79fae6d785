"""A finished dataset on read-only storage (the README's promise): a rerun of generate with its
config, merge, validate and inspect --out DIR succeed without writing; what does have to write
there ends in one line naming the folder (exit 2), never a traceback.

Tests run as root, where chmod does not stop a write: the dataset is bind-mounted read-only at
a second path (as a dataset copied to, or mounted from, read-only storage is read), and the
tests skip where mounting is not permitted."""
from __future__ import annotations

import contextlib
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("embreex")

from datagen.shards import SHARD_DIR, decode_sample, iter_shard  # noqa: E402
from test_datagen_generate import CONFIG, ENV, REPO, TINY, _run  # noqa: E402

# one scene, one sequence, 32x24: a finished dataset in seconds
SMALL = [*TINY, "scenes.count=1", "scenes.presets=[apartment]", "render.width=32", "render.height=24",
         "render.depth_format=png", "trajectory.keyframe_translation_m=0.5", "trajectory.keyframe_rotation_deg=30"]


def _generate(out: Path, *args):
    return [sys.executable, "-m", "datagen", "generate", "--config", str(CONFIG), f"out={out}", *SMALL, *args]


def _datagen(*args):
    return _run([sys.executable, "-m", "datagen", *map(str, args)])


@contextlib.contextmanager
def read_only(folder: Path, at: Path):
    """`folder` mounted read-only at `at` (skips the test where bind mounts are not permitted)."""
    at.mkdir(parents=True)
    r = subprocess.run(["mount", "--bind", str(folder), str(at)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"bind mounts are not permitted here: {r.stderr.strip() or r.returncode}")
    try:
        r = subprocess.run(["mount", "-o", "remount,bind,ro", str(at)], capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"read-only remounts are not permitted here: {r.stderr.strip() or r.returncode}")
        with pytest.raises(OSError):  # really read-only, for root too
            (at / "probe").write_text("x")
        yield at
    finally:
        subprocess.run(["umount", str(at)], check=True)


def _state(folder: Path) -> dict:
    return {p.relative_to(folder): (p.stat().st_mtime_ns, p.read_bytes() if p.is_file() else None)
            for p in sorted(folder.rglob("*"))}


# Every test here runs the CLIs on a generated or converted dataset (slow). The module-scoped
# dataset is built once: the file's tests stay on one xdist worker (`make test`).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("dataset_readonly")]


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ro") / "ds"
    subprocess.run(_generate(out), check=True, env=ENV, cwd=REPO, timeout=300, capture_output=True)
    return out


def _one_error_line(r, code: int) -> str:
    """The one error line (the last one; log lines before it say what the run found)."""
    lines = r.stderr.strip().splitlines()
    assert r.returncode == code and "Traceback" not in r.stderr, (r.returncode, r.stderr)
    errors = [ln for ln in lines if ln.startswith("error: ")]
    assert errors == lines[-1:], r.stderr
    return errors[0]


def test_finished_dataset_on_read_only_storage_is_rerun_merged_validated_and_inspected(finished, tmp_path):
    before = _state(finished)
    with read_only(finished, tmp_path / "ro") as ro:
        r = _run(_generate(ro))
        assert r.returncode == 0, r.stderr
        assert "nothing needed doing" in r.stderr and "1 sequences" in r.stderr, r.stderr
        r = _datagen("merge", ro)
        assert r.returncode == 0, r.stderr
        assert r.stdout.startswith(f"{ro}: 1 sequences, ") and "nothing needed doing" in r.stdout, r.stdout
        r = _datagen("validate", ro)
        assert (r.returncode, r.stdout.strip()) == (0, f"{ro}: OK"), r.stderr
        r = _datagen("inspect", ro, "--out", tmp_path / "pictures")
        assert r.returncode == 0, r.stderr
        assert (tmp_path / "pictures" / "summary.txt").is_file()
        assert {p.name for p in (tmp_path / "pictures").glob("contact_*.png")} == {"contact_proc-apartment-0_000.png"}
        # what the read-only copy holds is what was written: the frames decode as before
        shard = ro / SHARD_DIR / "train-000000.tar"
        frames = [decode_sample(s, strict=True) for s in iter_shard(shard)]
        assert len(frames) >= 2 and all(f.depth_m.dtype == np.float32 for f in frames)
    assert _state(finished) == before  # the writable original is untouched too


def test_inspect_without_out_on_read_only_storage_names_the_option(finished, tmp_path):
    with read_only(finished, tmp_path / "ro") as ro:
        line = _one_error_line(_datagen("inspect", ro), 2)
        assert str(ro / "inspect") in line and "--out" in line and "read-only" in line.lower(), line


def test_what_has_to_write_on_read_only_storage_says_so_in_one_line(finished, tmp_path):
    """A shard to regenerate, a manifest to rebuild, a new dataset below a read-only folder."""
    damaged = tmp_path / "damaged"
    shutil.copytree(finished, damaged)
    shard = damaged / SHARD_DIR / "train-000000.tar"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    no_manifest = tmp_path / "no_manifest"
    shutil.copytree(finished, no_manifest)
    (no_manifest / "manifest.json").unlink()
    with read_only(damaged, tmp_path / "ro_damaged") as ro:
        line = _one_error_line(_run(_generate(ro)), 2)
        assert f"error: {ro}: " in line and "read-only" in line.lower() and "1 sequence(s)" in line, line
    with read_only(no_manifest, tmp_path / "ro_no_manifest") as ro:
        line = _one_error_line(_datagen("merge", ro), 2)
        assert f"error: {ro}: " in line and "manifest.json" in line and "read-only" in line.lower(), line
        line = _one_error_line(_run(_generate(ro / "new")), 2)
        assert f"error: {ro / 'new'}: " in line and "read-only" in line.lower(), line
    assert not (no_manifest / "manifest.json").exists() and not (no_manifest / "new").exists()


def test_converted_dataset_on_read_only_storage_merges_validates_and_reruns(tmp_path):
    from test_convert_generic import build_folder

    build_folder(tmp_path / "src", np.random.default_rng(3))
    converted = tmp_path / "converted"
    r = _run([sys.executable, "-m", "training.data.convert", "--dataset", "folder", "--root", str(tmp_path / "src"),
              "--out", str(converted), "--quiet"])
    assert r.returncode == 0, r.stderr
    before = _state(converted)
    with read_only(converted, tmp_path / "ro") as ro:
        r = _datagen("merge", ro)
        assert r.returncode == 0 and "nothing needed doing" in r.stdout, (r.stdout, r.stderr)
        r = _datagen("validate", ro)
        assert (r.returncode, r.stdout.strip()) == (0, f"{ro}: OK"), r.stderr
        line = _one_error_line(_datagen("inspect", ro), 2)
        assert str(ro / "inspect") in line and "--out" in line, line
        # the converter rerun on its finished dataset, at the other path: nothing to write
        r = _run([sys.executable, "-m", "training.data.convert", "--dataset", "folder", "--root", str(tmp_path / "src"),
                  "--out", str(ro), "--quiet"])
        assert r.returncode == 0, r.stderr
    assert _state(converted) == before
