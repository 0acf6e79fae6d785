"""Benchmark sequence generation end to end: keyframes per second of `datagen generate`
(navigation build + start/goal + path + trajectory + checked perturbation + render + encode +
write shards and records) on the procedural default (configs/datagen/procedural.yaml), for 1 and
2 worker processes at 224x224 and 518x392.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/datagen.py [--repeats 1] [--workers 1 2]

Scene generation is timed once on its own (the scenes are cached and shared by every
measurement, as a rerun of `generate` would reuse them). Each measurement is a fresh
`python -m datagen generate` process writing a new folder, so process start-up, imports and
the spawn of workers are included. Results go to benchmarks/results/datagen.json and .md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from datagen.shards import read_manifest  # noqa: E402
from slamformer.core.io import atomic_write_json, atomic_write_text  # noqa: E402

CONFIG = ROOT / "configs" / "datagen" / "procedural.yaml"
RESOLUTIONS = [(224, 224), (518, 392)]


def _run(out: Path, cache: Path, width: int, height: int, workers: int) -> tuple[float, dict]:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "datagen", "generate", "--config", str(CONFIG), f"out={out}",
           f"scenes.cache_dir={cache}", f"render.width={width}", f"render.height={height}",
           "--workers", str(workers)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    return wall, read_manifest(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--resolutions", nargs="+", default=[f"{w}x{h}" for w, h in RESOLUTIONS],
                    help="WIDTHxHEIGHT; rows of other resolutions already in the results are kept")
    args = ap.parse_args()
    resolutions = [tuple(int(v) for v in r.split("x")) for r in args.resolutions]
    tmp = Path(tempfile.mkdtemp(prefix="bench_datagen_"))
    try:
        cache = tmp / "scenes"
        # scene generation alone: a tiny run that only needs the scenes (1 keyframe-sized image)
        t0 = time.perf_counter()
        _run(tmp / "warm", cache, 32, 24, 1)
        warm_wall = time.perf_counter() - t0
        rows = []
        for width, height in resolutions:
            for workers in args.workers:
                walls, loads = [], []
                for r in range(args.repeats):
                    loads.append(round(os.getloadavg()[0], 2))
                    out = tmp / f"run_{width}x{height}_{workers}_{r}"
                    wall, manifest = _run(out, cache, width, height, workers)
                    walls.append(wall)
                    shutil.rmtree(out)
                wall = min(walls)
                frames = manifest["totals"]["frames"]
                rows.append({"width": width, "height": height, "workers": workers, "sequences": manifest["totals"]["sequences"],
                             "keyframes": frames, "wall_s": round(wall, 2), "keyframes_per_s": round(frames / wall, 1),
                             "walls_s": [round(w, 2) for w in walls], "load_avg_1min_before": loads})
                print(rows[-1], flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    result = {
        "benchmark": "datagen generate, procedural default (configs/datagen/procedural.yaml)",
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "note": "keyframes/s = manifest frames / wall time of the whole `python -m datagen generate` process "
                "(scenes cached; includes imports, navigation grid builds, start/goal search, rendering with "
                "rejection, JPEG/PNG encoding and writing). The machine is shared with other jobs: treat "
                "numbers as indicative.",
        "first_run_with_scene_generation_s": round(warm_wall, 2),
        "rows": rows,
    }
    res_dir = ROOT / "benchmarks" / "results"
    old = res_dir / "datagen.json"
    if old.is_file():  # keep the rows of configurations not measured now
        measured = {(r["width"], r["height"], r["workers"]) for r in rows}
        kept = [r for r in json.loads(old.read_text()).get("rows", [])
                if (r["width"], r["height"], r["workers"]) not in measured]
        rows = sorted(kept + rows, key=lambda r: (r["width"] * r["height"], r["workers"]))
        result["rows"] = rows
    atomic_write_json(res_dir / "datagen.json", result)
    lines = ["# datagen: end-to-end generation throughput", "", result["note"], "",
             f"Machine: {result['machine']['cpus']} CPUs, {result['machine']['platform']}; measured {result['when']}.",
             f"First run including procedural generation of the 4 scenes (32x24 frames): "
             f"{result['first_run_with_scene_generation_s']} s.", "",
             "Wall time is the best of the repeats; the 1-minute load average before each repeat shows how "
             "busy the shared machine was (2 cores: a load above 2 means other jobs competed).", "",
             "| resolution | workers | sequences | keyframes | wall (s) | keyframes/s | all walls (s) | load before |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['width']}x{r['height']} | {r['workers']} | {r['sequences']} | {r['keyframes']} | "
                     f"{r['wall_s']} | {r['keyframes_per_s']} | {r.get('walls_s')} | {r.get('load_avg_1min_before', '')} |")
    atomic_write_text(res_dir / "datagen.md", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
