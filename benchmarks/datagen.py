"""Benchmark sequence generation end to end: keyframes per second of `datagen generate`
(navigation build + start/goal + path + trajectory + checked perturbation + render + encode +
write shards and records) on the procedural default (configs/datagen/procedural.yaml), for 1 and
2 worker processes at 224x224 and 518x392.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/datagen.py [--repeats 1] [--workers 1 2]

Baseline, measured in the same run on the same scene seeds: the scenes without their baked
lighting (`scenes.params.lighting=false`: unsubdivided, unlit); `lit / unlit` is what the
lighting (more triangles, the texture x vertex-colour shading) costs per keyframe (issue 14:
within 20 %). Trials alternate between the two (best of --repeats).

Scene generation is timed once on its own per variant (the scenes are cached and shared by every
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


VARIANTS = {"lit": [], "unlit": ["scenes.params.lighting=false"]}  # the configs as they are; the baseline


def _run(out: Path, cache: Path, width: int, height: int, workers: int, overrides=()) -> tuple[float, dict]:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "datagen", "generate", "--config", str(CONFIG), f"out={out}",
           f"scenes.cache_dir={cache}", f"render.width={width}", f"render.height={height}",
           "--workers", str(workers), *overrides]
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
    warm_walls = {}
    try:
        caches = {v: tmp / f"scenes_{v}" for v in VARIANTS}
        for variant, overrides in VARIANTS.items():
            # scene generation alone: a tiny run that only needs the scenes (1 keyframe-sized image)
            t0 = time.perf_counter()
            _run(tmp / f"warm_{variant}", caches[variant], 32, 24, 1, overrides)
            warm_walls[variant] = round(time.perf_counter() - t0, 2)
        rows = []
        for width, height in resolutions:
            for workers in args.workers:
                walls = {v: [] for v in VARIANTS}
                loads = []
                manifests = {}
                for r in range(args.repeats):
                    loads.append(round(os.getloadavg()[0], 2))
                    for variant, overrides in VARIANTS.items():  # alternate: load hits both alike
                        out = tmp / f"run_{variant}_{width}x{height}_{workers}_{r}"
                        wall, manifests[variant] = _run(out, caches[variant], width, height, workers, overrides)
                        walls[variant].append(wall)
                        shutil.rmtree(out)
                row = {"width": width, "height": height, "workers": workers, "load_avg_1min_before": loads}
                for variant in VARIANTS:
                    frames = manifests[variant]["totals"]["frames"]
                    wall = min(walls[variant])
                    row[variant] = {"sequences": manifests[variant]["totals"]["sequences"], "keyframes": frames,
                                    "wall_s": round(wall, 2), "keyframes_per_s": round(frames / wall, 1),
                                    "walls_s": [round(w, 2) for w in walls[variant]]}
                row["lit_over_unlit"] = round(row["lit"]["keyframes_per_s"] / row["unlit"]["keyframes_per_s"], 3)
                rows.append(row)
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
        "baseline": "unlit: the same scene seeds with scenes.params.lighting=false, measured in the same run",
        "first_run_with_scene_generation_s": warm_walls,
        "rows": rows,
    }
    res_dir = ROOT / "benchmarks" / "results"
    old = res_dir / "datagen.json"
    if old.is_file():  # keep the rows of configurations not measured now (same format only)
        measured = {(r["width"], r["height"], r["workers"]) for r in rows}
        kept = [r for r in json.loads(old.read_text()).get("rows", [])
                if "lit_over_unlit" in r and (r["width"], r["height"], r["workers"]) not in measured]
        rows = sorted(kept + rows, key=lambda r: (r["width"] * r["height"], r["workers"]))
        result["rows"] = rows
    atomic_write_json(res_dir / "datagen.json", result)
    lines = ["# datagen: end-to-end generation throughput", "", result["note"], "",
             f"Machine: {result['machine']['cpus']} CPUs, {result['machine']['platform']}; measured {result['when']}.",
             "First run including procedural generation of the scenes (32x24 frames), seconds: "
             + ", ".join(f"{v} {t}" for v, t in result["first_run_with_scene_generation_s"].items()) + ".", "",
             "Baseline: " + result["baseline"] + "; lit / unlit = keyframes/s ratio (issue 14 asks for at least 0.8).", "",
             "Wall time is the best of the repeats; the 1-minute load average before each repeat shows how "
             "busy the shared machine was (2 cores: a load above 2 means other jobs competed).", "",
             "| resolution | workers | keyframes (lit / unlit) | lit keyframes/s | unlit keyframes/s | lit / unlit | walls lit, unlit (s) | load before |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lit, unlit = r["lit"], r["unlit"]
        lines.append(f"| {r['width']}x{r['height']} | {r['workers']} | {lit['keyframes']} / {unlit['keyframes']} | "
                     f"{lit['keyframes_per_s']} | {unlit['keyframes_per_s']} | {r['lit_over_unlit']:.2f} | "
                     f"{lit['walls_s']}, {unlit['walls_s']} | {r['load_avg_1min_before']} |")
    atomic_write_text(res_dir / "datagen.md", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
