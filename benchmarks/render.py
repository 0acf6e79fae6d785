"""Builtin-backend RGB + z-depth rendering speed (frames per second) on CPU.

Scenes: a procedural multi-room scene (datagen.scenes.procedural), a 128k-triangle textured
multi-room scene built here, and dense textured meshes of ~1 M and ~2 M triangles (tessellated
rooms with many textured parts, like HM3D's glb release). Resolutions 224x224 and 518x392,
random camera poses inside the rooms, an off-centre principal point with fx != fy.

Throughput is measured with both cores used as RENDERING.md recommends: P processes, each with
its own single-threaded simulator, rendering their share of the frames at the same time
(fps = all frames / wall time). One process alone is reported too.

Reference points (habitat-sim 0.2.2 on llvmpipe, same 2-core machine, RGB + depth):
72 fps (224x224) and 36 fps (518x392) on a 128k-triangle scene; 7.0 and 6.6 fps on 2 M.
Ratios are printed against the 128k reference for the procedural scene and against the 2 M
reference for the dense meshes (no 1 M reference was measured: the 2 M one is the closest).

    OPENBLAS_NUM_THREADS=1 python benchmarks/render.py [--frames 25] [--trials 5] [--processes 2]

Writes benchmarks/results/render.json and render.md.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # spinning BLAS threads steal the other core

import argparse
import dataclasses
import logging
import multiprocessing as mp
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from slamformer.core.io import atomic_write_json, atomic_write_text  # noqa: E402
from slamformer.core.logs import add_logging_args, setup_logging  # noqa: E402

log = logging.getLogger("benchmarks.render")

RESOLUTIONS = [(224, 224), (518, 392)]
REFERENCE_FPS = {  # habitat-sim 0.2.2, llvmpipe, this machine
    "128k": {"224x224": 72.0, "518x392": 36.0},
    "2M": {"224x224": 7.0, "518x392": 6.6},
}


# ------------------------------------------------------------------ scenes
def _grid_quad(origin, du, dv, n_u, n_v):
    """A planar grid of n_u x n_v quads (2 triangles each) with UV = metres along du, dv."""
    iu, iv = np.meshgrid(np.arange(n_u + 1), np.arange(n_v + 1), indexing="ij")
    su, sv = iu / n_u, iv / n_v
    verts = origin + su.reshape(-1, 1) * du + sv.reshape(-1, 1) * dv
    uv = np.c_[su.reshape(-1) * np.linalg.norm(du), sv.reshape(-1) * np.linalg.norm(dv)]
    idx = (iu * (n_v + 1) + iv)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.c_[a, b, c], np.c_[a, c, d]])
    return verts, faces, uv


def _texture(rng, size=1024):
    from PIL import Image

    small = rng.integers(0, 255, (size // 16, size // 16, 3)).astype(np.uint8)
    img = np.asarray(Image.fromarray(small).resize((size, size), Image.BILINEAR)).copy()
    img[::64] = 255  # a grid of lines: high-frequency detail as in real scans
    img[:, ::64] = 255
    return Image.fromarray(img)


def build_dense_scene(path: Path, target_faces: int, seed: int = 0) -> int:
    """Two rooms side by side (8 x 3 x 6 m each) with tessellated walls, floor and ceiling and
    rows of textured spheres, ~target_faces triangles in parts of 8 materials. Returns the count."""
    import trimesh

    rng = np.random.default_rng(seed)
    textures = [_texture(rng) for _ in range(8)]
    parts = []
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.35)  # 5120 faces
    n_spheres = min(40, target_faces // 25000)  # clutter: depth edges and occlusion
    budget = max(target_faces - n_spheres * len(sphere.faces), 10000)
    # 2 rooms x (floor, ceiling, 4 walls) surfaces, split into 2x2 parts each: 48 parts.
    surfaces = []
    for x0 in (0.0, 8.0):
        surfaces += [
            (np.array([x0, 0, 0]), np.array([8.0, 0, 0]), np.array([0, 0, 6.0])),  # floor
            (np.array([x0, 3, 0]), np.array([0, 0, 6.0]), np.array([8.0, 0, 0])),  # ceiling
            (np.array([x0, 0, 0]), np.array([0, 3.0, 0]), np.array([8.0, 0, 0])),  # z = 0 wall
            (np.array([x0, 0, 6]), np.array([8.0, 0, 0]), np.array([0, 3.0, 0])),  # z = 6 wall
            (np.array([x0, 0, 0]), np.array([0, 0, 6.0]), np.array([0, 3.0, 0])),  # x = x0 wall
            (np.array([x0 + 8, 0, 0]), np.array([0, 3.0, 0]), np.array([0, 0, 6.0])),
        ]
    area = sum(np.linalg.norm(du) * np.linalg.norm(dv) for _, du, dv in surfaces)
    quads_per_m2 = budget / 2 / area
    for k, (o, du, dv) in enumerate(surfaces):
        for i in range(2):
            for j in range(2):
                po, pdu, pdv = o + i * du / 2 + j * dv / 2, du / 2, dv / 2
                lu, lv = np.linalg.norm(pdu), np.linalg.norm(pdv)
                s = np.sqrt(quads_per_m2)
                v, f, uv = _grid_quad(po, pdu, pdv, max(1, round(lu * s)), max(1, round(lv * s)))
                uv = uv + [i * lu, j * lv]  # continuous 1 m UV patches across parts
                mat = trimesh.visual.material.PBRMaterial(baseColorTexture=textures[(4 * k + 2 * i + j) % 8],
                                                          baseColorFactor=[255, 255, 255, 255])
                parts.append(trimesh.Trimesh(v, f, visual=trimesh.visual.TextureVisuals(uv=uv, material=mat), process=False))
    for s_i in range(n_spheres):
        m = sphere.copy()
        m.apply_translation([1.0 + (s_i % 10) * 1.5, 0.35 + (s_i // 20) * 1.5, 1.0 + ((s_i // 10) % 2) * 4.0])
        uv = np.c_[m.vertices[:, 0] + m.vertices[:, 2], m.vertices[:, 1]]
        mat = trimesh.visual.material.PBRMaterial(baseColorTexture=textures[s_i % 8], baseColorFactor=[255, 255, 255, 255])
        m.visual = trimesh.visual.TextureVisuals(uv=uv, material=mat)
        parts.append(m)
    scene = trimesh.Scene()
    for i, p in enumerate(parts):
        scene.add_geometry(p, geom_name=f"part{i:03d}")
    scene.export(str(path))
    return int(sum(len(p.faces) for p in parts))


def dense_poses(n: int, seed: int) -> list[np.ndarray]:
    """Cameras at 1-2 m height inside either room, looking roughly horizontally."""
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n):
        x0 = rng.choice([0.0, 8.0])
        eye = np.array([x0 + rng.uniform(0.5, 7.5), rng.uniform(1.0, 2.0), rng.uniform(0.5, 5.5)])
        yaw, pitch = rng.uniform(0, 2 * np.pi), rng.uniform(-0.4, 0.3)
        fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(pitch), np.sin(yaw) * np.cos(pitch)])
        poses.append(_look(eye, fwd))
    return poses


def _look(eye, fwd):
    z = fwd / np.linalg.norm(fwd)
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


def scene_poses(sim, n: int, seed: int) -> list[np.ndarray]:
    """Poses for a scene we did not build: navigable points + 1.5 m, else points in the bounds."""
    rng = np.random.default_rng(seed)
    try:
        floor = sim.sample_navigable(n, rng)
        eyes = floor + [0.0, 1.5, 0.0]
    except Exception as exc:  # navigation missing or failing: fall back to the bounding box
        log.warning("no navigable points (%s); sampling poses in the mesh bounds", exc)
        lo, hi = sim.mesh.vertices.min(0), sim.mesh.vertices.max(0)
        eyes = rng.uniform(lo + 0.3 * (hi - lo), hi - 0.3 * (hi - lo), (n, 3))
    poses = []
    for eye in eyes:
        yaw, pitch = rng.uniform(0, 2 * np.pi), rng.uniform(-0.4, 0.2)
        poses.append(_look(eye, np.array([np.cos(yaw) * np.cos(pitch), np.sin(pitch), np.sin(yaw) * np.cos(pitch)])))
    return poses


def intrinsics(width: int, height: int) -> np.ndarray:
    # ~70 degree horizontal FoV, off-centre principal point, fx != fy: the general case.
    fx = width / (2 * np.tan(np.radians(35)))
    return np.array([[fx, 0, width * 0.47], [0, fx * 1.02, height * 0.53], [0, 0, 1.0]])


# ------------------------------------------------------------------ timing
def _worker(mesh_npz, poses_bytes, jobs, frames, barrier, queue):
    """Render `frames` frames for each (width, height, trial) job, starting each job together
    with the other workers; report (job, start, end, frames, hit fraction, CPU seconds)."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    from datagen.sim.raycast import RayCaster
    from datagen.sim.render_mesh import RenderMesh

    with np.load(mesh_npz) as z:
        mesh = RenderMesh(**{k: z[k] for k in z.files})
    caster = RayCaster(mesh)  # what BuiltinSimulator.render runs
    poses = np.frombuffer(poses_bytes).reshape(-1, 4, 4)
    for job, (width, height, _trial) in enumerate(jobs):
        K = intrinsics(width, height)
        for T in poses[:3]:  # warm-up: BVH build, kernel load, buffers
            caster.render(K, width, height, T)
        barrier.wait()
        t0, c0 = time.perf_counter(), time.process_time()
        hits = 0.0
        for i in range(frames):
            _, depth = caster.render(K, width, height, poses[i % len(poses)])
            hits += float((depth > 0).mean())
        t1, c1 = time.perf_counter(), time.process_time()
        queue.put((job, t0, t1, frames, hits / frames, c1 - c0))
    caster.close()


def measure_scene(mesh_npz: Path, poses, resolutions, frames_per_proc, processes, trials) -> dict:
    """{(width, height): best-of-trials result} with `processes` workers rendering at once.
    Best of trials: other work on a shared machine only ever slows a run down."""
    ctx = mp.get_context("spawn")  # fresh interpreters: no inherited Embree/numba threads
    barrier = ctx.Barrier(processes)
    queue = ctx.Queue()
    jobs = [(w, h, t) for (w, h) in resolutions for t in range(trials)]
    poses_bytes = np.ascontiguousarray(np.stack(poses), dtype=np.float64).tobytes()
    procs = [ctx.Process(target=_worker, args=(str(mesh_npz), poses_bytes, jobs, frames_per_proc, barrier, queue))
             for _ in range(processes)]
    for p in procs:
        p.start()
    reports = [queue.get() for _ in range(processes * len(jobs))]
    for p in procs:
        p.join()
    best: dict = {}
    for job, (w, h, _t) in enumerate(jobs):
        rs = [r for r in reports if r[0] == job]
        start, end = min(r[1] for r in rs), max(r[2] for r in rs)
        frames = sum(r[3] for r in rs)
        # cpu_fps: frames per CPU-second of each process, summed: what the processes would
        # reach with a core each to themselves (a check on numbers taken on a loaded machine).
        res = {"fps": frames / (end - start), "frames": frames, "processes": processes,
               "cpu_fps": float(sum(r[3] / r[5] for r in rs)), "hit_fraction": float(np.mean([r[4] for r in rs]))}
        if (w, h) not in best or res["fps"] > best[(w, h)]["fps"]:
            best[(w, h)] = res
    return best


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=25, help="frames per process per measurement")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--trials", type=int, default=5, help="repeat each measurement, keep the best")
    parser.add_argument("--sizes", default="1000000,2000000", help="dense mesh triangle counts")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    add_logging_args(parser)
    args = parser.parse_args(argv)
    setup_logging(args.quiet, args.verbose)

    from datagen.scenes.base import SceneDescription
    from datagen.scenes.procedural import generate
    from datagen.sim import open_scene

    results = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                           "load_average_at_start": list(os.getloadavg())},
               "backend": "builtin", "processes": args.processes, "frames_per_process": args.frames,
               "reference_fps_habitat_0.2.2_llvmpipe": REFERENCE_FPS, "scenes": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # (name, mesh, triangles, poses, reference); None: taken from the opened scene (the
        # procedural scene's poses come from its navigation, so it is loaded once for both)
        scenes = [("procedural", generate(0, tmp / "procedural").mesh_path, None, None, "128k")]
        # The habitat reference's small scene had 128k triangles: measure one of that size too.
        path = tmp / "multiroom-128k.glb"
        n_faces = build_dense_scene(path, 128_000, seed=1)
        scenes.append(("multiroom-128k", path, n_faces, dense_poses(20, seed=1), "128k"))
        for target in (int(s) for s in args.sizes.split(",")):
            path = tmp / f"dense-{target}.glb"
            t0 = time.perf_counter()
            n_faces = build_dense_scene(path, target, seed=2)
            log.info("built %s (%d triangles) in %.1f s", path.name, n_faces, time.perf_counter() - t0)
            scenes.append((f"dense-{n_faces / 1e6:.1f}M", path, n_faces, dense_poses(20, seed=2), "2M"))

        for name, path, n_faces, poses, ref_key in scenes:
            t0 = time.perf_counter()
            with open_scene(SceneDescription(name, path)) as sim:
                load_s = time.perf_counter() - t0
                n_faces = sim.mesh.num_faces if n_faces is None else n_faces
                poses = scene_poses(sim, 20, seed=1) if poses is None else poses
                npz = tmp / f"{name}.npz"
                np.savez(npz, **dataclasses.asdict(sim.mesh))  # workers skip the GLB decode
            entry = {"scene": name, "triangles": n_faces, "load_s": round(load_s, 2), "reference": ref_key, "results": {}}
            multi = measure_scene(npz, poses, RESOLUTIONS, args.frames, args.processes, args.trials)
            single = measure_scene(npz, poses, RESOLUTIONS, args.frames, 1, args.trials)
            for width, height in RESOLUTIONS:
                key = f"{width}x{height}"
                m, s1 = multi[(width, height)], single[(width, height)]
                ref = REFERENCE_FPS[ref_key][key]
                entry["results"][key] = {"fps": round(m["fps"], 1), "fps_1_process": round(s1["fps"], 1),
                                         "cpu_fps": round(m["cpu_fps"], 1),
                                         "reference_fps": ref, "ratio": round(m["fps"] / ref, 2),
                                         "hit_fraction": round(m["hit_fraction"], 3)}
                print(f"{name:>16s} ({n_faces:>9,d} tris) {key:>8s}: {m['fps']:7.1f} fps "
                      f"({args.processes} proc), {s1['fps']:6.1f} fps (1 proc), cpu_fps {m['cpu_fps']:6.1f}; "
                      f"habitat ref {ref:5.1f} -> x{m['fps'] / ref:.2f}", flush=True)
            results["scenes"].append(entry)

    # The targets: beat habitat at every size, and by 4x on the 2 M-triangle scene.
    checks = []
    for e in results["scenes"]:
        for key, r in e["results"].items():
            need = 4.0 if e["reference"] == "2M" and e["triangles"] >= 1_900_000 else 1.0
            checks.append({"scene": e["scene"], "resolution": key, "ratio": r["ratio"], "required": need,
                           "ok": r["ratio"] >= need})
    results["targets"] = checks
    for c in checks:
        print(f"{'PASS' if c['ok'] else 'FAIL'}: {c['scene']} {c['resolution']} x{c['ratio']:.2f} (need x{c['required']:.0f})")

    results["machine"]["load_average_at_end"] = list(os.getloadavg())
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "render.json", results)
    lines = ["# Builtin backend render speed (RGB + z-depth)", "",
             f"{args.processes} processes x 1 thread, {args.frames} frames each, on {os.cpu_count()} CPUs; "
             "reference: habitat-sim 0.2.2 on llvmpipe, same machine (128k reference for the procedural "
             "scene, 2M reference for the dense meshes).", "",
             f"Load average (1, 5, 15 min) at start: {', '.join(f'{x:.2f}' for x in results['machine']['load_average_at_start'])}, "
             f"at end: {', '.join(f'{x:.2f}' for x in results['machine']['load_average_at_end'])}; a load above 2 means other "
             "jobs shared the two cores and wall-clock fps understate the renderer. Best of "
             f"{args.trials} trials; cpu_fps = frames per CPU-second of each process, summed (the rate with a core "
             "per process).", "",
             "| scene | triangles | resolution | fps | fps (1 process) | cpu_fps | habitat ref | ratio |",
             "|---|---|---|---|---|---|---|---|"]
    for e in results["scenes"]:
        for key, r in e["results"].items():
            lines.append(f"| {e['scene']} | {e['triangles']:,} | {key} | {r['fps']} | {r['fps_1_process']} | {r['cpu_fps']} | "
                         f"{r['reference_fps']} | {r['ratio']}x |")
    lines += ["", "Targets (beat the reference everywhere, 4x on 2 M triangles): "
              + ("all met" if all(c["ok"] for c in checks) else
                 "NOT met: " + ", ".join(f"{c['scene']} {c['resolution']}" for c in checks if not c["ok"]))]
    atomic_write_text(args.out / "render.md", "\n".join(lines) + "\n")
    print(f"wrote {args.out / 'render.json'} and render.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
