"""Torch-free import of datagen, atomic writes, logging conventions."""
import logging
import os
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from slamformer.core import io as cio
from slamformer.core import logs

REPO = Path(__file__).resolve().parents[1]

BLOCK_TORCH = textwrap.dedent(
    """
    import sys
    class _Block:
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError("torch is blocked in this test")
            return None
    sys.meta_path.insert(0, _Block())
    """
)


def _modules_importable_without_torch():
    """datagen modules present in the tree (all of them must import without torch)."""
    names = []
    for p in sorted((REPO / "datagen").rglob("*.py")):
        rel = p.relative_to(REPO).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if parts[-1] == "__main__":
            continue
        names.append(".".join(parts))
    return names + ["slamformer", "slamformer.core.geometry", "slamformer.core.config", "slamformer.core.logs"]


@pytest.mark.slow
def test_datagen_imports_without_torch():
    mods = _modules_importable_without_torch()
    code = BLOCK_TORCH + "import importlib\n" + "".join(f"importlib.import_module({m!r})\n" for m in mods)
    code += "assert 'torch' not in sys.modules\nprint('ok')\n"
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr


def test_blocking_actually_blocks_torch():
    # The guard above must be able to fail: importing the torch twin is refused under it.
    code = BLOCK_TORCH + "import slamformer.geometry\n"
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert r.returncode != 0 and "torch is blocked" in r.stderr


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    target = tmp_path / "a" / "out.json"
    cio.atomic_write_json(target, {"v": 1})
    with pytest.raises(RuntimeError):
        with cio.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text().strip().replace(" ", "").replace("\n", "") == '{"v":1}'
    assert [p.name for p in target.parent.iterdir()] == ["out.json"]  # no temp left behind


def test_quiet_disables_progress_and_info(caplog):
    logs.setup_logging(quiet=True)
    try:
        assert logging.getLogger().level == logging.WARNING
        assert logs.progress(range(3)).disable
        assert logs.progress(range(3), disable=False).disable  # --quiet wins over a caller's choice
    finally:
        logs.setup_logging(quiet=False)
    assert logging.getLogger().level == logging.INFO
    assert not logs.progress(range(3), disable=False).disable


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_atomic_writes_follow_the_umask(tmp_path, umask):
    """Files get 0o666 minus the umask, like open(): a dataset written under umask 022 is
    readable by a training job of another user (mkstemp alone gives 0o600)."""
    import numpy as np

    from datagen.shards import Frame, write_shard

    old = os.umask(umask)
    try:
        assert cio.current_umask() == umask
        cio.atomic_write_json(tmp_path / "a.json", {"v": 1})
        with cio.atomic_path(tmp_path / "b.bin") as tmp:
            tmp.write_bytes(b"x")
        frame = Frame(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32), np.eye(3), np.eye(4))
        write_shard(tmp_path / "shards" / "train-000000.tar", [("s", [frame])])
        plain = tmp_path / "plain"
        plain.write_text("x")
    finally:
        os.umask(old)
    want = 0o666 & ~umask
    assert stat.S_IMODE(plain.stat().st_mode) == want  # what open() gives: the reference
    for p in (tmp_path / "a.json", tmp_path / "b.bin", tmp_path / "shards" / "train-000000.tar"):
        assert stat.S_IMODE(p.stat().st_mode) == want, (p, oct(p.stat().st_mode))
