"""The attention benchmark script runs end to end (tiny size, one case) and records ratios."""
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_attention_benchmark_smoke(tmp_path):
    out = tmp_path / "attention.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "attention.py"), "--quiet", "size=tiny", "height=28",
           "width=42", "frames=[3]", "modes=[causal]", "repeats=1", f"out={out}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"),
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    runs = json.loads(out.read_text())["runs"]
    (key, run), = runs.items()
    assert key == "cpu-tiny-28x42-fp32-fwd-decoder"
    (row,) = run["ratios"]
    assert row["mode"] == "causal" and row["frames"] == 3 and row["fast_impl"] == "blocks"
    assert row["tokens"] == 3 * 11 and row["fast_ms"] > 0 and row["dense_ms"] > 0
    assert row["time_dense_over_fast"] == round(row["dense_ms"] / row["fast_ms"], 2)
    assert "| causal | 3 | 33 | blocks |" in out.with_suffix(".md").read_text()
