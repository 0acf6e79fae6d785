"""The builtin renderer's engines side by side: the rasteriser against Embree 4 ray packets.

What `datagen.sim.raycast.auto_engine` is set from: for each scene of benchmarks/render.py
(the procedural scenes and the 1 M-triangle dense mesh, the same poses and K) and resolution,
both engines render the same frames in one process with one thread, trials alternating, best
of trials; the ratio divides two numbers measured here, and the engines' depth maps of the same
frames are compared so the ratio is known to compare the same work.

    OPENBLAS_NUM_THREADS=1 python benchmarks/render_engines.py [--frames 20] [--trials 3]

Writes benchmarks/results/render_engines.json and render_engines.md.
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one thread each

import argparse
import logging
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from render import (PROCEDURAL_PRESETS, REPO, RESOLUTIONS, build_dense_scene, dense_poses,  # noqa: E402
                    intrinsics, procedural_poses)

from slamformer.core.io import atomic_write_json, atomic_write_text  # noqa: E402
from slamformer.core.logs import add_logging_args, setup_logging  # noqa: E402

log = logging.getLogger("benchmarks.render_engines")
ENGINES = ("raster", "packets")


def _ms_per_frame(caster, K, width, height, poses, frames: int) -> float:
    t0 = time.perf_counter()
    for i in range(frames):
        caster.render(K, width, height, poses[i % len(poses)])
    return (time.perf_counter() - t0) / frames * 1e3


def measure(mesh, poses, frames: int, trials: int) -> dict:
    from datagen.sim.raycast import RayCaster

    casters = {e: RayCaster(mesh, threads=1, engine=e) for e in ENGINES}
    out = {}
    try:
        for width, height in RESOLUTIONS:
            K = intrinsics(width, height)
            for c in casters.values():  # warm-up: compilation, BVH, buffers at this size
                for T in poses[:3]:
                    c.render(K, width, height, T)
            best = {e: float("inf") for e in ENGINES}
            for _ in range(trials):
                for e, c in casters.items():
                    best[e] = min(best[e], _ms_per_frame(c, K, width, height, poses, frames))
            depths = {e: [c.render(K, width, height, T)[1] for T in poses[:5]] for e, c in casters.items()}
            diff = [np.median(np.abs(a[(a > 0) & (b > 0)] - b[(a > 0) & (b > 0)]))
                    for a, b in zip(depths["raster"], depths["packets"])]
            out[f"{width}x{height}"] = {"raster_ms": round(best["raster"], 2), "packets_ms": round(best["packets"], 2),
                                        "packets_over_raster": round(best["packets"] / best["raster"], 2),
                                        "depth_median_diff_mm": round(float(np.median(diff)) * 1e3, 4)}
    finally:
        for c in casters.values():
            c.close()
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=20, help="frames per measurement")
    parser.add_argument("--trials", type=int, default=3, help="repeat each measurement, keep the best")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    add_logging_args(parser)
    args = parser.parse_args(argv)
    setup_logging(args.quiet, args.verbose)

    from datagen.scenes.procedural import generate
    from datagen.sim import embree4, open_scene
    from datagen.sim.raycast import RASTER_FACES_PER_PIXEL, RASTER_MAX_FACES
    from datagen.sim.render_mesh import load_render_mesh

    if not embree4.available():
        print("Embree 4 library not found next to embreex: no ray packets to compare", file=sys.stderr)
        return 1
    results = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                           "load_average_at_start": list(os.getloadavg())},
               "frames": args.frames, "trials": args.trials, "raster_max_faces": RASTER_MAX_FACES,
               "raster_faces_per_pixel": RASTER_FACES_PER_PIXEL, "scenes": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scenes = []
        for i, preset in enumerate(PROCEDURAL_PRESETS):
            desc = generate(i, tmp / "procedural", preset=preset)
            with open_scene(desc) as sim:
                scenes.append((f"procedural-{preset}", desc.mesh_path, procedural_poses(sim, 20, seed=1)))
        path = tmp / "dense.glb"
        build_dense_scene(path, 1_000_000, seed=2)
        scenes.append(("dense-1.0M", path, dense_poses(20, seed=2)))
        for name, mesh_path, poses in scenes:
            mesh = load_render_mesh(mesh_path)
            entry = {"scene": name, "triangles": int(mesh.num_faces),
                     "results": measure(mesh, poses, args.frames, args.trials)}
            for key, r in entry["results"].items():
                print(f"{name:>22s} {key:>8s}: raster {r['raster_ms']:7.2f} ms, packets {r['packets_ms']:7.2f} ms "
                      f"-> packets / raster x{r['packets_over_raster']:.2f}", flush=True)
            results["scenes"].append(entry)
    results["machine"]["load_average_at_end"] = list(os.getloadavg())
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "render_engines.json", results)
    atomic_write_text(args.out / "render_engines.md", _markdown(results))
    print(f"wrote {args.out / 'render_engines.json'} and render_engines.md")
    return 0


def _markdown(results: dict) -> str:
    m = results["machine"]
    lines = ["# Builtin render engines: rasteriser vs Embree 4 ray packets (RGB + z-depth)", "",
             f"One process, one thread, {results['frames']} frames per measurement, best of {results['trials']} "
             f"alternating trials, on {m['cpus']} CPUs (Python {m['python']}). Scenes, poses and K as "
             "benchmarks/render.py. Load average (1, 5, 15 min) at start: "
             f"{', '.join(f'{x:.2f}' for x in m['load_average_at_start'])}, at end: "
             f"{', '.join(f'{x:.2f}' for x in m['load_average_at_end'])}.", "",
             f"`auto` rasterises meshes up to {results['raster_max_faces']:,} triangles, and larger ones up to "
             f"{results['raster_faces_per_pixel']} triangles per pixel.", "",
             "| scene | triangles | resolution | raster ms | packets ms | packets / raster | depth diff (median, mm) |",
             "|---|---|---|---|---|---|---|"]
    for e in results["scenes"]:
        for key, r in e["results"].items():
            lines.append(f"| {e['scene']} | {e['triangles']:,} | {key} | {r['raster_ms']} | {r['packets_ms']} | "
                         f"{r['packets_over_raster']}x | {r['depth_median_diff_mm']} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except KeyboardInterrupt:
        print("interrupted: nothing written", file=sys.stderr)
        raise SystemExit(130)
