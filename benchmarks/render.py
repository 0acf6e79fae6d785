"""RGB + z-depth rendering speed of the builtin backend and habitat-sim, side by side.

Both backends render the same scenes, poses and K in the same run, each in its own process with
one thread (NUMBA_NUM_THREADS=1 and builtin render_threads=1; LP_NUM_THREADS=1 for habitat's
llvmpipe), through `Simulator.render` (what datagen runs). Trials alternate between the
backends (best of trials: other work on a shared machine only ever slows a run down), and each
ratio divides two numbers measured here. Where habitat_sim does not import, only the builtin
numbers are written and the ratios are missing (the run says so).

Scenes: procedural scenes (datagen.scenes.procedural: small, textured) and two kinds of mesh of
>= 1 M triangles built here: dense textured meshes (tessellated rooms in many textured parts, like
HM3D's glb release: habitat culls whole parts outside the view) and the procedural house
subdivided into one untextured mesh (the scene of issue 12's table; one part, as a scan's single
PLY mesh, so habitat draws every triangle). Resolutions 224x224 and 518x392; a centred
square-pixel K (habitat renders no other without a crop), ~70 degree horizontal field of view.
A few frames of both backends are also compared (median z-depth difference where both hit) so
the ratio is known to compare the same work.

    OPENBLAS_NUM_THREADS=1 python benchmarks/render.py [--frames 30] [--trials 3] [--sizes 1000000]
        [--subdivided 1300000]

Targets (issue 12): builtin >= 1.5x habitat-sim on the procedural scenes, >= 4x on meshes of
1 M triangles or more. Writes benchmarks/results/render.json and render.md.
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS", "LP_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one thread each; spawned workers inherit it

import argparse
import importlib.util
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
from datagen.sim.camera import look_at  # noqa: E402

log = logging.getLogger("benchmarks.render")

RESOLUTIONS = [(224, 224), (518, 392)]
HFOV_DEG = 70.0
PROCEDURAL_PRESETS = ["apartment", "house"]
TARGET_PROCEDURAL, TARGET_DENSE = 1.5, 4.0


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


def build_subdivided_scene(source: Path, path: Path, target_faces: int) -> int:
    """`source`'s geometry as one mesh, its edges split until it has at least target_faces
    triangles (the fewest above that that a bisection on the longest edge finds: splitting is in
    steps), in one plain grey material (no texture). Returns the count."""
    import trimesh

    mesh = trimesh.load(str(source), force="mesh")
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    # the longest edge allowed: ~area / e^2 triangles, so bracket sqrt(area / target) by 4x
    guess = float(np.sqrt(mesh.area / target_faces))
    short, long = guess / 4, guess * 4  # too many and too few triangles
    best = None
    for _ in range(10):
        edge = float(np.sqrt(short * long))
        v, f = trimesh.remesh.subdivide_to_size(vertices, faces, max_edge=edge, max_iter=40)
        if len(f) >= target_faces:
            short = edge
            if best is None or len(f) < len(best[1]):
                best = (v, f)
        else:
            long = edge
    if best is None:
        raise RuntimeError(f"could not subdivide {source} to {target_faces} triangles")
    v, f = best
    material = trimesh.visual.material.PBRMaterial(baseColorFactor=[180, 170, 160, 255])
    out = trimesh.Trimesh(v, f, visual=trimesh.visual.TextureVisuals(material=material), process=False)
    trimesh.Scene(out).export(str(path))
    return len(f)


def dense_poses(n: int, seed: int) -> list[np.ndarray]:
    """Cameras at 1-2 m height inside either room, looking roughly horizontally."""
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n):
        x0 = rng.choice([0.0, 8.0])
        eye = np.array([x0 + rng.uniform(0.5, 7.5), rng.uniform(1.0, 2.0), rng.uniform(0.5, 5.5)])
        yaw, pitch = rng.uniform(0, 2 * np.pi), rng.uniform(-0.4, 0.3)
        fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(pitch), np.sin(yaw) * np.cos(pitch)])
        poses.append(look_at(eye, eye + fwd))
    return poses


def procedural_poses(sim, n: int, seed: int) -> list[np.ndarray]:
    """Cameras 1.4 m above navigable points of the main island, random yaw, slight pitch."""
    rng = np.random.default_rng(seed)
    eyes = sim.sample_navigable(n, rng, main_island=True) + [0.0, 1.4, 0.0]
    poses = []
    for eye in eyes:
        yaw, pitch = rng.uniform(0, 2 * np.pi), rng.uniform(-0.4, 0.2)
        poses.append(look_at(eye, eye + [np.cos(yaw) * np.cos(pitch), np.sin(pitch), np.sin(yaw) * np.cos(pitch)]))
    return poses


def intrinsics(width: int, height: int) -> np.ndarray:
    from datagen.sim.camera import centered_pinhole

    return centered_pinhole(width, height, HFOV_DEG)


# ------------------------------------------------------------------ timing
def _worker(backend: str, mesh_path: str, conn) -> None:
    """Open the scene with one backend (one thread) and answer ("measure", w, h, frames, poses)
    with (fps, hit fraction) and ("render", w, h, poses) with the depth maps, until "stop"."""
    from datagen.scenes.base import SceneDescription
    from datagen.sim import open_scene

    try:
        t0 = time.perf_counter()
        options = {"render_threads": 1} if backend == "builtin" else None
        sim = open_scene(SceneDescription(f"bench-{backend}", Path(mesh_path)), backend=backend, backend_options=options)
        conn.send(("ready", time.perf_counter() - t0))
    except Exception as exc:  # reported to the parent, which records it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    with sim:
        while True:
            msg = conn.recv()
            if msg[0] == "stop":
                break
            _, width, height, frames, poses = msg
            K = intrinsics(width, height)
            for T in poses[:3]:  # warm-up: BVH / shaders / sensors at this geometry
                sim.render(K, width, height, T)
            if msg[0] == "render":
                conn.send([sim.render(K, width, height, T)[1] for T in poses])
                continue
            hits = 0.0
            t0 = time.perf_counter()
            for i in range(frames):
                _, depth = sim.render(K, width, height, poses[i % len(poses)])
                hits += float((depth > 0).mean())
            conn.send((frames / (time.perf_counter() - t0), hits / frames))


class Backend:
    """A worker process holding one backend's simulator for one scene."""

    def __init__(self, ctx, backend: str, mesh_path: Path):
        self.name = backend
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker, args=(backend, str(mesh_path), child), daemon=True)
        self.proc.start()
        status, value = self.conn.recv()
        if status == "error":
            self.proc.join()
            raise RuntimeError(f"{backend}: {value}")
        self.load_s = value

    def ask(self, *msg):
        self.conn.send(msg)
        return self.conn.recv()

    def close(self) -> None:
        self.conn.send(("stop",))
        self.proc.join()


def measure_scene(mesh_path: Path, poses, backends: list[str], frames: int, trials: int) -> dict:
    """{backend: {"load_s", "WxH": {"fps", "hit_fraction"}}, "depth_median_diff_mm": {...}}."""
    ctx = mp.get_context("spawn")  # fresh interpreters: no inherited threads or GL contexts
    workers = [Backend(ctx, b, mesh_path) for b in backends]
    out: dict = {w.name: {"load_s": round(w.load_s, 2)} for w in workers}
    try:
        for width, height in RESOLUTIONS:
            key = f"{width}x{height}"
            best = {w.name: (0.0, 0.0) for w in workers}
            for _trial in range(trials):
                for w in workers:  # alternate: load changes hit both backends alike
                    fps, hit = w.ask("measure", width, height, frames, poses)
                    if fps > best[w.name][0]:
                        best[w.name] = (fps, hit)
            for w in workers:
                out[w.name][key] = {"fps": round(best[w.name][0], 1), "hit_fraction": round(best[w.name][1], 3)}
            if len(workers) == 2:  # the same frames from both: same work, same answers
                a, b = (np.stack(w.ask("render", width, height, 0, poses[:5])) for w in workers)
                both = (a > 0) & (b > 0)
                out.setdefault("depth_median_diff_mm", {})[key] = round(float(np.median(np.abs(a - b)[both])) * 1e3, 3)
                out.setdefault("hit_mask_agreement", {})[key] = round(float(np.mean((a > 0) == (b > 0))), 4)
    finally:
        for w in workers:
            w.close()
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=30, help="frames per measurement")
    parser.add_argument("--trials", type=int, default=3, help="repeat each measurement, keep the best")
    parser.add_argument("--sizes", default="1000000", help="dense textured mesh triangle counts (comma-separated)")
    parser.add_argument("--subdivided", type=int, default=1_300_000,
                        help="triangles of the subdivided untextured procedural house (0: leave it out)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    add_logging_args(parser)
    args = parser.parse_args(argv)
    if args.subdivided < 0:
        parser.error(f"--subdivided {args.subdivided}: a triangle count must be >= 0 (0 leaves the scene out)")
    setup_logging(args.quiet, args.verbose)

    from datagen.scenes.procedural import generate
    from datagen.sim import open_scene

    backends = ["builtin"]
    if importlib.util.find_spec("habitat_sim") is not None:
        backends.append("habitat")
    else:
        print("habitat_sim does not import here: builtin numbers only, no ratios", flush=True)
    results = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                           "load_average_at_start": list(os.getloadavg())},
               "backends": backends, "threads_per_backend": 1, "frames": args.frames, "trials": args.trials,
               "hfov_deg": HFOV_DEG, "scenes": []}
    if "habitat" in backends:
        import habitat_sim

        results["habitat_sim_version"] = habitat_sim.__version__
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scenes = []  # (name, kind, mesh path, triangles, poses)
        for i, preset in enumerate(PROCEDURAL_PRESETS):
            desc = generate(i, tmp / "procedural", preset=preset)
            with open_scene(desc) as sim:  # builtin: triangle count and navigable poses
                scenes.append((f"procedural-{preset}", "procedural", desc.mesh_path, sim.mesh.num_faces,
                               procedural_poses(sim, 20, seed=1)))
        for target in (int(s) for s in args.sizes.split(",") if s):
            path = tmp / f"dense-{target}.glb"
            t0 = time.perf_counter()
            n_faces = build_dense_scene(path, target, seed=2)
            log.info("built %s (%d triangles) in %.1f s", path.name, n_faces, time.perf_counter() - t0)
            scenes.append((f"dense-{n_faces / 1e6:.1f}M", "dense", path, n_faces, dense_poses(20, seed=2)))
        if args.subdivided:
            house = next(s for s in scenes if s[0] == "procedural-house")
            path = tmp / "subdivided-house.glb"
            t0 = time.perf_counter()
            n_faces = build_subdivided_scene(house[2], path, args.subdivided)
            log.info("built %s (%d triangles) in %.1f s", path.name, n_faces, time.perf_counter() - t0)
            scenes.append((f"subdivided-house-{n_faces / 1e6:.1f}M", "dense", path, n_faces, house[4]))

        for name, kind, path, n_faces, poses in scenes:
            measured = measure_scene(path, poses, backends, args.frames, args.trials)
            entry = {"scene": name, "kind": kind, "triangles": int(n_faces), "backends": measured, "results": {}}
            for width, height in RESOLUTIONS:
                key = f"{width}x{height}"
                r = {b: measured[b][key]["fps"] for b in backends}
                if "habitat" in backends:
                    r["ratio"] = round(r["builtin"] / r["habitat"], 2)
                    r["depth_median_diff_mm"] = measured["depth_median_diff_mm"][key]
                    r["hit_mask_agreement"] = measured["hit_mask_agreement"][key]
                entry["results"][key] = r
                hab = f", habitat {r['habitat']:6.1f} fps -> builtin x{r['ratio']:.2f}" if "ratio" in r else ""
                print(f"{name:>22s} ({n_faces:>9,d} tris) {key:>8s}: builtin {r['builtin']:6.1f} fps{hab}", flush=True)
            results["scenes"].append(entry)

    checks = []
    if "habitat" in backends:
        for e in results["scenes"]:
            need = TARGET_PROCEDURAL if e["kind"] == "procedural" else TARGET_DENSE
            for key, r in e["results"].items():
                checks.append({"scene": e["scene"], "resolution": key, "ratio": r["ratio"], "required": need,
                               "ok": r["ratio"] >= need})
    results["targets"] = checks
    for c in checks:
        print(f"{'PASS' if c['ok'] else 'FAIL'}: {c['scene']} {c['resolution']} x{c['ratio']:.2f} (need x{c['required']:g})")

    results["machine"]["load_average_at_end"] = list(os.getloadavg())
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "render.json", results)
    atomic_write_text(args.out / "render.md", _markdown(results))
    print(f"wrote {args.out / 'render.json'} and render.md")
    return 0


def _markdown(results: dict) -> str:
    m = results["machine"]
    has_habitat = "habitat" in results["backends"]
    lines = ["# Render speed: builtin backend vs habitat-sim (RGB + z-depth), side by side", "",
             f"One process and one thread per backend, {results['frames']} frames per measurement, best of "
             f"{results['trials']} alternating trials, on {m['cpus']} CPUs (Python {m['python']}"
             + (f", habitat-sim {results.get('habitat_sim_version')} on llvmpipe" if has_habitat else "") + "). "
             f"Centred K, {results['hfov_deg']:g} degree horizontal field of view.", "",
             f"Load average (1, 5, 15 min) at start: {', '.join(f'{x:.2f}' for x in m['load_average_at_start'])}, "
             f"at end: {', '.join(f'{x:.2f}' for x in m['load_average_at_end'])}; above 2, other jobs shared the two "
             "cores (both backends alike, as trials alternate).", ""]
    if not has_habitat:
        lines += ["habitat_sim did not import in this run: builtin numbers only, no ratios.", ""]
    lines += ["| scene | triangles | resolution | builtin fps | habitat fps | builtin / habitat | depth diff (median, mm) |",
              "|---|---|---|---|---|---|---|"]
    for e in results["scenes"]:
        for key, r in e["results"].items():
            lines.append(f"| {e['scene']} | {e['triangles']:,} | {key} | {r['builtin']} | {r.get('habitat', '-')} | "
                         f"{str(r['ratio']) + 'x' if 'ratio' in r else '-'} | {r.get('depth_median_diff_mm', '-')} |")
    checks = results["targets"]
    if checks:
        lines += ["", f"Targets (builtin >= {TARGET_PROCEDURAL:g}x habitat on procedural scenes, >= {TARGET_DENSE:g}x on "
                  ">= 1 M triangles): " + ("all met" if all(c["ok"] for c in checks) else
                                           "NOT met: " + ", ".join(f"{c['scene']} {c['resolution']} "
                                                                   f"(x{c['ratio']:.2f})" for c in checks if not c["ok"]))]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
