"""Procedural scene generation: time, triangles, GLB sizes, rooms and floors per preset, and the
region lookup's load and query time (datagen.scenes.procedural, datagen.scenes.semantic).

    OPENBLAS_NUM_THREADS=1 python benchmarks/scenes.py [--seeds 4] [--texture-size 256]

Writes benchmarks/results/scenes.json and scenes.md.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from datagen.scenes.layout import PRESETS  # noqa: E402
from datagen.scenes.procedural import generate  # noqa: E402
from datagen.scenes.semantic import RegionLookup  # noqa: E402
from slamformer.core.io import atomic_write_json, atomic_write_text  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--texture-size", type=int, default=256)
    args = ap.parse_args()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for preset in PRESETS:
            stats = {k: [] for k in ("gen_s", "triangles", "glb_mb", "semantic_glb_mb", "regions", "floors",
                                     "route_estimate_m", "lookup_load_s", "lookup_query_us")}
            for seed in range(args.seeds):
                t = time.perf_counter()
                s = generate(seed, tmp, preset=preset, texture_size=args.texture_size)
                stats["gen_s"].append(time.perf_counter() - t)
                stats["triangles"].append(s.metadata["num_triangles"])
                stats["glb_mb"].append(s.mesh_path.stat().st_size / 1e6)
                stats["semantic_glb_mb"].append(s.semantic_mesh_path.stat().st_size / 1e6)
                stats["regions"].append(s.metadata["regions"])
                stats["floors"].append(s.metadata["floors"])
                stats["route_estimate_m"].append(s.metadata["longest_route_estimate_m"])
                t = time.perf_counter()
                rl = RegionLookup.from_scene(s)
                stats["lookup_load_s"].append(time.perf_counter() - t)
                lo, hi = rl.mesh.bounds
                pts = np.random.default_rng(seed).uniform(lo, hi, (2000, 3))
                t = time.perf_counter()
                rl.regions_of(pts)
                stats["lookup_query_us"].append((time.perf_counter() - t) / len(pts) * 1e6)
            rows[preset] = {k: {"min": round(float(np.min(v)), 3), "mean": round(float(np.mean(v)), 3),
                                "max": round(float(np.max(v)), 3)} for k, v in stats.items()}
    out = {"machine": platform.platform(), "cpus": os.cpu_count(), "seeds": args.seeds,
           "texture_size": args.texture_size, "presets": rows}
    res = REPO / "benchmarks" / "results"
    res.mkdir(parents=True, exist_ok=True)
    atomic_write_json(res / "scenes.json", out, indent=1)
    cols = ["gen_s", "triangles", "glb_mb", "semantic_glb_mb", "regions", "floors", "route_estimate_m",
            "lookup_load_s", "lookup_query_us"]
    lines = [f"# Procedural scenes ({args.seeds} seeds per preset, {args.texture_size} px textures, {platform.machine()}, "
             f"{os.cpu_count()} CPUs)", "", "| preset | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for preset, r in rows.items():
        lines.append(f"| {preset} | " + " | ".join(f"{r[c]['min']:g}-{r[c]['max']:g}" for c in cols) + " |")
    atomic_write_text(res / "scenes.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
