"""The attention benchmark script, run end to end on the tiny size: what it records is checked
against independent computation (token counts and mask size from the patch grid, the executor
the device resolves to, an A/A control), the rendered table against the JSON, and results
recorded earlier under another key survive the in-place update."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from slamformer.model import SLAMFormerConfig

pytestmark = pytest.mark.slow  # the benchmark script end to end

ROOT = Path(__file__).resolve().parents[1]


def _bench(*overrides):
    cmd = [sys.executable, str(ROOT / "benchmarks" / "attention.py"), "--quiet", "size=tiny", *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"),
                          timeout=300)


def test_attention_benchmark_records_what_it_measured(tmp_path):
    out = tmp_path / "attention.json"
    # a run recorded earlier (the committed CPU one) must be kept as it is
    committed = json.loads((ROOT / "benchmarks" / "results" / "attention.json").read_text())["runs"]
    old_key, old_run = next(iter(committed.items()))
    out.write_text(json.dumps({"runs": {old_key: old_run}}))

    proc = _bench("height=28", "width=42", "frames=[3]", "modes=[causal,full]", "repeats=3", f"out={out}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    runs = json.loads(out.read_text())["runs"]
    assert runs[old_key] == old_run
    assert set(runs) == {old_key, "cpu-tiny-28x42-fp32-fwd-decoder"}
    run = runs["cpu-tiny-28x42-fp32-fwd-decoder"]

    # tokens per frame from the patch grid: (28/14) * (42/14) patches + the decoder's registers
    c = SLAMFormerConfig()
    P = (28 // c.patch_size) * (42 // c.patch_size) + c.num_register_tokens
    assert run["tokens_per_frame"] == P == 11
    rows = {r["mode"]: r for r in run["ratios"]}
    assert set(rows) == {"causal", "full"}
    for mode, r in rows.items():
        assert r["frames"] == 3 and r["tokens"] == 3 * P
        assert r["fast_impl"] == "blocks"  # what 'auto' means on a CPU
        assert r["dense_mask_mb"] == round((3 * P) ** 2 / 2 ** 20, 1)
        for k in ("fast_ms", "dense_ms", "fast_wall_ms_min", "dense_wall_ms_min"):
            assert r[k] > 0, (mode, k)
        # the times are real measurements: the minimum over repeats is at most the median
        assert r["fast_wall_ms_min"] <= r["fast_ms_median"] and r["dense_wall_ms_min"] <= r["dense_ms_median"]
    # In full mode both executors run the same unmasked attention (an A/A control): a ratio far
    # from 1 means the two were not timed alike (warm-up counted for one, different inputs...).
    assert 1 / 3 < rows["full"]["time_dense_over_fast"] < 3, rows["full"]

    # the Markdown table shows the JSON's numbers in its columns, and keeps the earlier run
    md = out.with_suffix(".md").read_text()
    assert f"## {old_key}" in md and "## cpu-tiny-28x42-fp32-fwd-decoder" in md
    section = md.split("## cpu-tiny-28x42-fp32-fwd-decoder", 1)[1].split("\n## ", 1)[0]
    table = [line.strip("|").split("|") for line in section.splitlines() if line.startswith("| ")]  # no |---|
    header = [h.strip() for h in table[0]]
    by_mode = {cells[0].strip(): dict(zip(header, (x.strip() for x in cells))) for cells in table[1:]}
    for mode, r in rows.items():
        cells = by_mode[mode]
        assert int(cells["tokens"]) == r["tokens"] and cells["fast impl"] == r["fast_impl"]
        assert float(cells["fast ms"]) == r["fast_ms"] and float(cells["dense ms"]) == r["dense_ms"]
        assert float(cells["time ratio"]) == r["time_dense_over_fast"]
        assert float(cells["mem ratio"]) == r["mem_dense_over_fast"]


def test_attention_benchmark_rejects_a_bad_mode_without_writing(tmp_path):
    out = tmp_path / "attention.json"
    proc = _bench("height=28", "width=42", "frames=[2]", "modes=[sideways]", "repeats=1", f"out={out}")
    assert proc.returncode != 0 and "sideways" in proc.stderr
    assert not out.exists() and not out.with_suffix(".md").exists()
