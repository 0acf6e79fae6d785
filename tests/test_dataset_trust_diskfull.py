"""A disk that fills up during `datagen generate`: one line per failed sequence and a final
line saying why nothing was made (it said "no scenes or trajectories were planned", after a
traceback), exit 1; a real full file system: a 300 KiB tmpfs (mounting needs root; skipped
elsewhere)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from _mounts import small_tmpfs

pytestmark = pytest.mark.slow  # the generator's CLI on a full disk

REPO = Path(__file__).resolve().parents[1]


def test_generate_on_a_full_disk_says_so_in_one_line_per_sequence(tmp_path):
    with small_tmpfs(tmp_path / "small", "300k") as small:
        r = subprocess.run([sys.executable, "-m", "datagen", "generate", "--config", "configs/datagen/procedural.yaml",
                            f"out={small / 'ds'}", "scenes.count=1", "scenes.presets=[apartment]",
                            "trajectories_per_scene=1", "render.width=64", "render.height=48",
                            f"scenes.cache_dir={tmp_path / 'cache'}", "--quiet"],
                           cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 1, r.stderr[-3000:]
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert any("proc-apartment-0_000 failed" in ln and "No space left on device" in ln for ln in lines), lines
    assert "No space left on device" in lines[-1] and "no scenes or trajectories were planned" not in lines[-1]
