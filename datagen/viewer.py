"""`python -m datagen inspect DATASET --viewer [MODE] [--save PATH]`: a generated dataset in rerun
(the `viz` extra): per scene its mesh, per sequence the planned and the perturbed poses, every
frame's RGB and depth. Only reads the dataset (it may be read-only); writes only `--save`.

Entities (each scene in its own world, metres, Y up; cameras OpenCV axes):

    scenes/<scene>                          ViewCoordinates RIGHT_HAND_Y_UP (static)
    scenes/<scene>/mesh                     the scene's .glb as it is (Asset3D, static), where found:
                                            the dataset's scene cache (DATASET/scenes/<scene>/ or
                                            scenes.cache_dir), HM3D's scenes.root, or a procedural
                                            scene rebuilt from its preset and seed (the generator is
                                            deterministic; this code's generator version)
    scenes/<scene>/<seq>/planned_path       the dense planned camera path (trajectories/<seq>.npz)
    scenes/<scene>/<seq>/perturbed_path     the keyframes' (perturbed) camera centres
    scenes/<scene>/<seq>/start_goal         start and goal (generated data)
    scenes/<scene>/<seq>/camera             per frame: its pose (Transform3D) and camera (Pinhole)
    scenes/<scene>/<seq>/camera/image       its RGB as stored (the shard's JPEG/PNG bytes)
    scenes/<scene>/<seq>/camera/depth       its z-depth, uint16 millimetres (meter = 1000)
    scenes/<scene>/<seq>/planned_camera     per frame: the planned pose it was perturbed from

Timeline `frame`: the frame index within its sequence. Converted datasets (no planned poses,
no scene mesh) show their frames and poses. Torch-free.
"""
from __future__ import annotations

import json
import logging
import re
import tempfile
from pathlib import Path

import numpy as np

from slamformer.core.logs import progress
from slamformer.core.viewer import open_stream, pinhole, require_rerun, transform

from .shards import SHARD_DIR, ShardFormatError, decode_sample, iter_shard, read_manifest, split_key

log = logging.getLogger(__name__)

APP_ID = "slamformer-datagen"
PERTURBED = (230, 60, 30)
PLANNED = (30, 110, 230)
PROCEDURAL_ID = re.compile(r"proc-(.+)-(\d+)")


def entity_part(name: str) -> str:
    """A scene or sequence id as one entity path part (converted ids may hold '/')."""
    return re.sub(r"[^A-Za-z0-9_.\-]+", "-", str(name)).strip("-") or "x"


def scene_mesh(dataset: Path, manifest: dict, scene_id: str) -> tuple[bytes | None, str]:
    """(the scene's .glb bytes, where they came from), or (None, why not)."""
    from .sources import DESCRIPTION, load_description
    sc = (manifest.get("config") or {}).get("scenes") or {}
    folders = [dataset / "scenes" / scene_id]
    if sc.get("cache_dir"):
        folders.append(Path(sc["cache_dir"]) / scene_id)
    for folder in folders:
        if (folder / DESCRIPTION).is_file():
            desc = load_description(folder)
            if Path(desc.mesh_path).is_file() and str(desc.mesh_path).endswith(".glb") and \
                    not str(desc.mesh_path).endswith(".basis.glb"):
                return Path(desc.mesh_path).read_bytes(), f"the scene cache ({desc.mesh_path})"
    if sc.get("source") == "hm3d" and sc.get("root"):
        hits = sorted(Path(sc["root"]).glob(f"{sc.get('split') or 'train'}/*-{scene_id}/{scene_id}.glb"))
        if hits:
            return hits[0].read_bytes(), f"HM3D ({hits[0]})"
        return None, f"not found under scenes.root {sc['root']} (only the habitat .basis.glb, or moved?)"
    m = PROCEDURAL_ID.fullmatch(scene_id)
    if sc.get("source") == "procedural" and m:
        from .scenes.procedural import GENERATOR_VERSION, generate
        with tempfile.TemporaryDirectory(prefix="datagen-viewer-") as tmp:
            desc = generate(int(m.group(2)), tmp, preset=m.group(1), scene_id=scene_id, **(sc.get("params") or {}))
            data = Path(desc.mesh_path).read_bytes()
        return data, (f"rebuilt from preset {m.group(1)!r} seed {m.group(2)} (not cached in the dataset; procedural "
                      f"generator version {GENERATOR_VERSION}: a dataset made by another version saw another mesh)")
    return None, "the dataset records no scene mesh (converted data, or the scene cache was not kept)"


def _trajectory(dataset: Path, seq: dict) -> dict | None:
    path = dataset / seq.get("trajectory", f"trajectories/{seq['id']}.npz")
    if not path.is_file():
        return None
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _raw_frames(dataset: Path, seq: dict):
    shard = dataset / SHARD_DIR / seq["shard"]
    if not shard.is_file():
        raise ShardFormatError(f"{shard}: shard of sequence '{seq['id']}' is missing")
    seen = False
    for raw in iter_shard(shard):
        sid, _ = split_key(raw["__key__"])
        if sid == seq["id"]:
            seen = True
            yield raw
        elif seen:
            return  # a sequence is stored contiguously


def blueprint(scenes: dict):
    """Per scene: an overview and the view from its first sequence's camera (the mesh as that
    frame's camera sees it, to hold against its RGB), and each sequence's RGB and depth."""
    import rerun.blueprint as rrb
    per_scene = []
    for s, seqs in scenes.items():
        camera = f"scenes/{s}/{seqs[0]}/camera"
        per_scene.append(rrb.Vertical(
            rrb.Spatial3DView(origin=f"scenes/{s}", name=s),
            rrb.Spatial3DView(origin=f"scenes/{s}", name=f"{s} from {seqs[0]}'s camera",
                              contents=["$origin/**", f"- {camera}/depth"],
                              eye_controls=rrb.archetypes.EyeControls3D(tracking_entity=camera)),
            row_shares=[3, 2], name=s))
    views2d = [rrb.Vertical(rrb.Spatial2DView(origin=f"scenes/{s}/{q}/camera", contents="$origin/image", name=f"{q} rgb"),
                            rrb.Spatial2DView(origin=f"scenes/{s}/{q}/camera", contents="$origin/depth", name=f"{q} depth"),
                            name=q)
               for s, seqs in scenes.items() for q in seqs]
    main = per_scene[0] if len(per_scene) == 1 else rrb.Tabs(*per_scene)
    side = views2d[0] if len(views2d) == 1 else rrb.Tabs(*views2d)
    return rrb.Blueprint(rrb.Horizontal(main, side, column_shares=[3, 1]), collapse_panels=True)


def show_dataset(dataset_dir, *, save: str = "", live: str = "auto", url: str = "", sequences=(), max_sequences: int = 0,
                 mesh: bool = True, grpc_port: int = 9876, web_port: int = 9090):
    """Log the chosen sequences (default: all, or the first `max_sequences`) to rerun; returns the
    open stream's `Stream` after closing it. Raises ViewerError / ValueError for user mistakes."""
    require_rerun()  # first: without rerun-sdk nothing else is worth reading
    dataset = Path(dataset_dir)
    manifest = read_manifest(dataset)
    seqs = manifest["sequences"]
    if sequences:
        by_id = {s["id"]: s for s in seqs}
        unknown = [i for i in sequences if i not in by_id]
        if unknown:
            shown = ", ".join(list(by_id)[:8]) + (" ..." if len(by_id) > 8 else "")
            raise ValueError(f"{dataset}: no sequence(s) {', '.join(unknown)} in the manifest (it has: {shown or 'none'})")
        seqs = [by_id[i] for i in sequences]
    elif max_sequences > 0:
        seqs = seqs[:max_sequences]
    if not seqs:
        raise ValueError(f"{dataset}: the manifest lists no sequences to show")
    scenes: dict[str, list[str]] = {}
    for s in seqs:
        scenes.setdefault(entity_part(s.get("scene_id") or s["id"]), []).append(entity_part(s["id"]))
    stream = open_stream(APP_ID, save=save, live=live, url=url, grpc_port=grpc_port, web_port=web_port,
                         blueprint=blueprint(scenes), name=dataset.name, live_flag="--viewer", save_flag="--save")
    rr, rec = stream.rr, stream.rec
    try:
        done_scenes = set()
        for s in progress(seqs, desc="viewer", unit="sequence"):
            scene_id = str(s.get("scene_id") or s["id"])
            root = f"scenes/{entity_part(scene_id)}"
            if scene_id not in done_scenes:
                done_scenes.add(scene_id)
                rec.log(root, rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
                if mesh:
                    data, where = scene_mesh(dataset, manifest, scene_id)
                    if data is not None:
                        rec.log(f"{root}/mesh", rr.Asset3D(contents=data, media_type="model/gltf-binary"), static=True)
                        log.info("%s: mesh from %s", scene_id, where)
                    else:
                        log.info("%s: no mesh shown: %s", scene_id, where)
            _log_sequence(rr, rec, dataset, s, f"{root}/{entity_part(s['id'])}")
    finally:
        stream.close()
    return stream


def _log_sequence(rr, rec, dataset: Path, seq: dict, base: str) -> None:
    traj = _trajectory(dataset, seq)
    if traj is not None and "planned_cam2world" in traj:
        rec.log(f"{base}/planned_path", rr.LineStrips3D([traj["planned_cam2world"][:, :3, 3]], colors=[PLANNED]), static=True)
    if seq.get("start") is not None and seq.get("goal") is not None:
        rec.log(f"{base}/start_goal", rr.Points3D([seq["start"], seq["goal"]], colors=[(40, 200, 40), (220, 20, 20)],
                                                   labels=["start", "goal"], radii=[0.12, 0.12]), static=True)
    centres = []
    for raw in _raw_frames(dataset, seq):
        fr = decode_sample(raw)
        h, w = fr.depth_m.shape
        rec.set_time("frame", sequence=int(fr.frame_index))
        rec.log(f"{base}/camera", transform(rr, fr.cam2world), pinhole(rr, fr.K, w, h, plane=0.3, color=PERTURBED))
        ext = next(k for k in ("rgb.jpg", "rgb.png") if k in raw)
        rec.log(f"{base}/camera/image", rr.EncodedImage(contents=raw[ext], media_type=f"image/{'jpeg' if ext == 'rgb.jpg' else 'png'}"))
        mm = np.round(np.where(np.isfinite(fr.depth_m), fr.depth_m, 0) * 1000.0)
        rec.log(f"{base}/camera/depth", rr.DepthImage(np.where(mm <= 65535, mm, 0).astype(np.uint16), meter=1000.0))
        planned = fr.info.get("planned_cam2world")
        if planned is not None:
            rec.log(f"{base}/planned_camera", transform(rr, np.asarray(planned, float)),
                    pinhole(rr, fr.K, w, h, plane=0.2, color=PLANNED))
        centres.append(fr.cam2world[:3, 3])
    if len(centres) >= 2:
        rec.log(f"{base}/perturbed_path", rr.LineStrips3D([np.array(centres)], colors=[PERTURBED]), static=True)
    rec.log(f"{base}/info", rr.TextDocument(json.dumps({k: v for k, v in seq.items() if k != "K"}, indent=1, default=str)),
            static=True)
