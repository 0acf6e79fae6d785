"""Sequence generation: the per-sequence pipeline, the per-scene job and the parallel,
resumable driver. Torch-free.

Per sequence: start/goal from the semantic annotations (datagen.startgoal) -> shortest path ->
dense camera trajectory and keyframes (datagen.trajectory) -> perturbed, checked, rendered
keyframes (datagen.perturb) -> one shard (datagen.shards.write_shard) -> the planned
trajectory (`trajectories/<sequence_id>.npz`) -> a done-record (`shards/<shard>.json`).

Output layout of a dataset folder:
    manifest.json                 rebuilt from the records at the end of every run (written
                                  only when its content changed)
    config.yaml, run.json         the resolved config and its hash (a rerun must match)
    shards/<split>-NNNNNN.tar     one sequence per shard, NNNNNN = global sequence index
    shards/<split>-NNNNNN.json    its record: written last; a sequence is finished only when
                                  its tar and a "done" record for this job (index and id) exist
                                  and the tar has the size and sha256 the record holds;
                                  "skipped" records (a property of the scene) are final too,
                                  "unavailable" (unreadable scene files) and "error" are retried
    trajectories/<id>.npz         dense planned poses, keyframe indices and perturbed poses
    scenes/<key>/                 cached procedural scenes

A rerun of a finished dataset with its config writes nothing, also where the dataset lies at
another path now (moved, copied, mounted read-only): `out` and `scenes.cache_dir` say where a
run read and wrote, not what the dataset holds, and are recorded (config.yaml, the manifest's
`config`) by the runs that write something. Work left to do where the folder cannot be written
is refused before it starts (DatasetNotWritable: one line naming the folder, exit 2).

Determinism: every random stream comes from numpy SeedSequence([seed, crc32(scene key),
trajectory index, purpose]), so poses and images do not depend on worker count, order, array
sharding or resumption. Workers are spawned processes (Embree/numba and fork do not mix), each
opening its own simulator per scene, and die with their parent.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import json
import logging
import multiprocessing as mp
import os
import queue as queue_mod
import signal
import time
import zlib
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np

from slamformer.core.config import ConfigError, config_hash, config_to_dict, save_config
from slamformer.core.io import atomic_path, atomic_write_json
from slamformer.core.logs import progress

from . import __version__
from .clearance import ClearanceChecker
from .config import DatagenConfig, check_config
from .path_shaping import WallDistance, shape_path
from .route import extend_route
from .perturb import perturb_and_render, smooth_perturbation
from . import manifest as manifest_mod
from .manifest import ErrorEntry, Manifest, SequenceEntry, SkippedEntry
from .shards import SHARD_DIR, Frame, file_digest, read_manifest, shard_damage, shard_name, write_shard
from .sim.camera import centered_pinhole
from .sources import SceneEntry, list_scenes, materialize
from .startgoal import NoValidPair, floor_index, region_candidates, sample_start_goal, scene_floor_levels
from .trajectory import plan_camera_trajectory, select_keyframes

log = logging.getLogger(__name__)

TRAJ_DIR = "trajectories"
# SeedSequence purposes (the last entropy word)
_SCENE_STREAM = 2 ** 31 - 1  # per-scene draws (floors, candidates), "trajectory index" slot
_START_GOAL, _TRAJECTORY, _PERTURB, _ROUTE = 0, 1, 2, 3


# ---------------------------------------------------------------- planning the run
@dataclass(frozen=True)
class SequenceJob:
    index: int  # global sequence index (over the whole scene list)
    scene: SceneEntry
    trajectory: int  # index within the scene
    split: str

    @property
    def sequence_id(self) -> str:
        return f"{self.scene.key}_{self.trajectory:03d}"

    @property
    def shard(self) -> str:
        return shard_name(self.split, self.index)

    @property
    def record_name(self) -> str:
        return self.shard[:-len(".tar")] + ".json"


def trajectories_per_scene(cfg: DatagenConfig, n_scenes: int) -> list[int]:
    if cfg.num_trajectories > 0:
        base, extra = divmod(cfg.num_trajectories, max(n_scenes, 1))
        return [base + (1 if i < extra else 0) for i in range(n_scenes)]
    return [cfg.trajectories_per_scene] * n_scenes


def plan_jobs(cfg: DatagenConfig, scenes: list[SceneEntry]) -> list[SequenceJob]:
    jobs, idx = [], 0
    for entry, n in zip(scenes, trajectories_per_scene(cfg, len(scenes))):
        for t in range(n):
            jobs.append(SequenceJob(idx, entry, t, cfg.split))
            idx += 1
    return jobs


def takes_stairs(trajectory: int, fraction: float) -> bool:
    """Whether trajectory k of a multi-floor scene must change floor: exactly floor(n * fraction)
    of the first n trajectories do, spread evenly."""
    return int(np.floor((trajectory + 1) * fraction + 1e-9)) > int(np.floor(trajectory * fraction + 1e-9))


def rng_for(seed: int, scene_key: str, trajectory: int, purpose: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(scene_key.encode()), trajectory, purpose]))


def intrinsics(cfg: DatagenConfig) -> np.ndarray:
    r = cfg.render
    return centered_pinhole(r.width, r.height, r.hfov_deg)


def without_location(config: dict) -> dict:
    """A config dict without where the run reads and writes (`out`, `scenes.cache_dir`): what
    the dataset holds does not depend on them, so two folders with the same content agree and
    a dataset that lies elsewhere now (moved, copied, mounted read-only) is unchanged."""
    d = json.loads(json.dumps(config))  # a deep copy, tuples as lists (as in a file)
    d.pop("out", None)
    if isinstance(d.get("scenes"), dict):
        d["scenes"].pop("cache_dir", None)
    return d


def hashed_config(cfg: DatagenConfig) -> dict:
    """The config without where it is written (two folders with the same content agree)."""
    return without_location(config_to_dict(cfg))


def read_record(out: Path, job: SequenceJob) -> Optional[dict]:
    path = out / SHARD_DIR / job.record_name
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def record_matches(rec: dict, job: SequenceJob) -> bool:
    """Whether `rec` was written for `job` (same global index and sequence id): a record left by
    a plan in which this index belonged to another sequence counts for nothing."""
    return rec.get("index") == job.index and (rec.get("sequence") or {}).get("id") == job.sequence_id


def shard_intact(out: Path, rec: dict) -> bool:
    """Whether the shard a done-record names exists with the size and sha256 the record holds."""
    return shard_damage(out / SHARD_DIR / rec["sequence"]["shard"], rec.get("shard_bytes"), rec.get("shard_sha256")) is None


# Record statuses: "done" and "skipped" (a property of the scene: no long-enough path, no usable
# floor, a procedural layout that cannot be built) are final; "unavailable" (the scene's files
# cannot be read) and "error" (anything unexpected) are retried by every rerun.
FINAL_STATUSES = ("done", "skipped")


def is_finished(out: Path, job: SequenceJob, chash: str, rec: Optional[dict]) -> bool:
    """Whether `rec` (the job's record as read by read_record, None when absent) makes the job
    final under config hash `chash`. A done-record whose shard is missing, truncated or
    corrupt does not (the sequence is generated again)."""
    if rec is None or rec.get("config_hash") != chash or not record_matches(rec, job):
        return False
    if rec.get("status") == "done":
        if shard_intact(out, rec):
            return True
        log.warning("%s: shard missing, truncated or corrupt; generating sequence %s again", job.shard, job.sequence_id)
        return False
    return rec.get("status") == "skipped"


def check_environment(cfg: DatagenConfig) -> None:
    """Configuration and environment problems, found before any scene is touched (ConfigError:
    one line, exit 2), so they never turn into per-scene skip records."""
    from .sim.base import _BACKENDS

    backend = cfg.sim.backend
    if backend not in _BACKENDS:
        raise ConfigError(f"config key 'sim.backend': unknown backend '{backend}'; choose one of {sorted(_BACKENDS)}")
    if backend == "habitat" and importlib.util.find_spec("habitat_sim") is None:
        from .sim.habitat import INSTALL_HINT

        raise ConfigError(f"config key 'sim.backend': the habitat backend needs habitat-sim, which is not installed "
                          f"here; install it with: {INSTALL_HINT}")
    if cfg.scenes.source == "procedural":
        from .scenes.procedural import SceneGenerationError, resolve_params

        for preset in dict.fromkeys(cfg.scenes.presets):
            try:  # unknown presets and parameters, values out of range
                resolve_params(preset, np.random.default_rng(0), dict(cfg.scenes.params))
            except SceneGenerationError as exc:
                raise ConfigError(f"config keys 'scenes.presets' / 'scenes.params': {exc}") from None


# ---------------------------------------------------------------- one sequence
@dataclass
class SceneContext:
    """Everything per scene that all its sequences share."""

    entry: SceneEntry
    description: object
    sim: object
    clearance: ClearanceChecker
    levels: np.ndarray
    candidates: tuple


def open_scene_context(entry: SceneEntry, cfg: DatagenConfig) -> SceneContext:
    """Materialise and open the scene; draw its floor levels and start/goal candidates from the
    scene's own random stream (the same for every trajectory and every rerun)."""
    from .sim import open_scene

    desc = materialize(entry, cfg)
    s = cfg.sim
    sim = open_scene(desc, backend=s.backend,
                     backend_options={"render_threads": s.render_threads} if s.backend == "builtin" else None,
                     agent_height=s.agent_height, agent_radius=s.agent_radius, agent_max_climb=s.agent_max_climb,
                     agent_max_slope=s.agent_max_slope, cell_size=s.cell_size, cell_height=s.cell_height)
    try:
        rng = rng_for(cfg.seed, entry.key, _SCENE_STREAM, 0)
        levels = scene_floor_levels(sim, rng)
        candidates = region_candidates(sim, rng, cfg.start_goal.candidates)
        checker = ClearanceChecker.for_simulator(sim)
    except BaseException:
        sim.close()
        raise
    return SceneContext(entry, desc, sim, checker, levels, candidates)


def _frames(ctx: SceneContext, cfg: DatagenConfig, traj, keys: np.ndarray, rng: np.random.Generator,
            stats: dict, report: Callable, smooth=None) -> Iterator[Frame]:
    """Perturbed, rendered keyframes, produced lazily so a long sequence is encoded as it is
    rendered instead of held in memory. smooth: the perturbed dense trajectory (mode "smooth",
    datagen.perturb.smooth_perturbation), None for independent draws."""
    K = intrinsics(cfg)
    r = cfg.render
    sim = ctx.sim
    max_depth = cfg.perturb.max_depth_m

    def render(T):
        rgb, depth = sim.render(K, r.width, r.height, T)
        # beyond max_depth_m (through a window, down a long hall) is stored as invalid
        return rgb, np.where(depth <= max_depth, depth, 0.0).astype(np.float32)

    for k in keys:
        planned = traj.cam2world[k]
        pk = perturb_and_render(planned, rng, cfg.perturb, ctx.clearance, render,
                                smooth=None if smooth is None else smooth.at(k),
                                rejections=stats["rejections"], dropped=stats["dropped_by_reason"])
        report(("advance", ctx.entry.key, 1))
        if pk is None:
            stats["dropped_keyframes"] += 1
            continue
        stats["fallbacks"] += int(pk.fallback)
        floor_pt = traj.floor_points[k]
        region = int(sim.region_of(floor_pt))
        floor = int(floor_index(floor_pt[1], ctx.levels))
        stats["regions"].add(region)
        stats["floors"].add(floor)
        stats["kept"].append(int(k))
        stats["keyframe_cam2world"].append(pk.cam2world)
        yaw, pitch, roll = (float(a) for a in pk.angles_deg)
        yield Frame(
            rgb=pk.rgb, depth_m=pk.depth_m, K=K, cam2world=pk.cam2world,
            timestamp=float(k) * cfg.trajectory.step_m,  # seconds at 1 m/s (sweeps: one step each)
            is_keyframe=True,
            meta={
                "planned_cam2world": planned,
                "perturbation": {"rotation_deg": {"yaw": yaw, "pitch": pitch, "roll": roll},
                                 "translation_m": [float(t) for t in pk.translation_m]},
                "floor_index": floor,
                "region_id": region,
                "dense_index": int(k),
                "arclength_m": float(traj.arclength[k]),
                "look_around": bool(traj.look_around[k]),
            },
        )


def generate_sequence(ctx: SceneContext, job: SequenceJob, cfg: DatagenConfig, out: Path, chash: str,
                      report: Callable = lambda m: None) -> dict:
    """Plan, render and write one sequence; returns its record (also written to disk)."""
    t0 = time.perf_counter()
    key = job.scene.key
    sg_cfg = cfg.start_goal
    if not sg_cfg.require_floor_change and len(ctx.levels) > 1 and \
            takes_stairs(job.trajectory, sg_cfg.floor_change_fraction):
        sg_cfg = dataclasses.replace(sg_cfg, require_floor_change=True)
    sg = sample_start_goal(ctx.sim, rng_for(cfg.seed, key, job.trajectory, _START_GOAL), sg_cfg,
                           ctx.levels, ctx.candidates)
    path = np.asarray(ctx.sim.shortest_path(sg.start, sg.goal), dtype=np.float64)
    if len(path) < 2:
        raise NoValidPair(f"the planner found no path between the sampled start and goal ({sg.geodesic_m:.1f} m)")
    # further goals chained on until the route has crossed start_goal.min_regions rooms
    route = extend_route(ctx.sim, rng_for(cfg.seed, key, job.trajectory, _ROUTE), path, sg.goal, ctx.candidates,
                         cfg.start_goal)
    shaping = free_view = None
    walk = route.path  # the path the camera walks: the route, shaped (the npz keeps all three)
    if cfg.trajectory.path_shaping:  # walk like a person: away from walls, not ending at one
        t = cfg.trajectory
        walls = WallDistance.for_simulator(ctx.sim)
        shaping = shape_path(route.path, ctx.sim, walls, target_clearance_m=t.path_clearance_m,
                             end_free_view_m=t.end_free_view_m, max_trim_m=t.end_max_trim_m,
                             camera_height_m=t.camera_height_m)
        walk = shaping.points
        free_view = lambda eye, yaw: walls.free_view_from(eye, (np.sin(yaw), np.cos(yaw)))  # noqa: E731
    traj = plan_camera_trajectory(walk, cfg.trajectory, rng_for(cfg.seed, key, job.trajectory, _TRAJECTORY),
                                  free_view)
    perturb_rng = rng_for(cfg.seed, key, job.trajectory, _PERTURB)
    # smooth mode: keyframes are chosen on the perturbed poses (steps stay near tau)
    smooth = smooth_perturbation(traj.cam2world, cfg.trajectory.step_m, cfg.perturb, perturb_rng)
    keys = select_keyframes(traj.cam2world if smooth is None else smooth.cam2world,
                            cfg.trajectory.keyframe_translation_m, cfg.trajectory.keyframe_rotation_deg)
    report(("total", key, len(keys), job.sequence_id))
    stats = {"dropped_keyframes": 0, "dropped_by_reason": {}, "fallbacks": 0, "rejections": {}, "regions": set(),
             "floors": set(), "kept": [], "keyframe_cam2world": []}
    shards_dir = out / SHARD_DIR
    for stale in shards_dir.glob(f".{job.shard}.*.tmp"):  # left by a killed run
        stale.unlink(missing_ok=True)
    frames = _frames(ctx, cfg, traj, keys, perturb_rng, stats, report, smooth)
    summary = write_shard(shards_dir / job.shard, [(job.sequence_id, frames)], rgb_format=cfg.render.rgb_format,
                          depth_format=cfg.render.depth_format, jpeg_quality=cfg.render.jpeg_quality)
    num_frames = summary[0]["num_frames"]
    traj_path = out / TRAJ_DIR / f"{job.sequence_id}.npz"
    with atomic_path(traj_path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, planned_cam2world=traj.cam2world, floor_points=traj.floor_points,
                                arclength=traj.arclength, look_around=traj.look_around,
                                keyframe_indices=np.asarray(stats["kept"], int),
                                keyframe_cam2world=np.asarray(stats["keyframe_cam2world"]).reshape(-1, 4, 4),
                                path=path, route_path=route.path, walked_path=walk, goals=np.asarray(route.goals),
                                start=sg.start, goal=sg.goal)
    if num_frames < 2:
        (shards_dir / job.shard).unlink(missing_ok=True)
        traj_path.unlink(missing_ok=True)
        raise NoValidPair(f"only {num_frames} keyframe(s) passed the pose checks")
    r = cfg.render
    sequence = {
        "id": job.sequence_id,
        "index": job.index,
        "scene_id": ctx.description.scene_id,
        "shard": job.shard,
        "num_frames": num_frames,
        "path_length_m": float(traj.arclength[-1]),
        "start_goal_geodesic_m": float(sg.geodesic_m),
        "floors": sorted(stats["floors"]),
        "regions": sorted(x for x in stats["regions"] if x >= 0),
        "category": ctx.description.category or (job.scene.preset or None),
        "width": r.width,
        "height": r.height,
        "K": intrinsics(cfg).tolist(),
        "trajectory": f"{TRAJ_DIR}/{job.sequence_id}.npz",
        "start": sg.start.tolist(),
        "goal": sg.goal.tolist(),
        "start_region": sg.start_region,
        "goal_region": sg.goal_region,
        # rejected candidate poses and dropped keyframes, by reason (datagen.perturb)
        "rejections": dict(sorted(stats["rejections"].items())),
        "dropped_keyframes": dict(sorted(stats["dropped_by_reason"].items())),
    }
    shard_bytes, shard_sha256 = file_digest(shards_dir / job.shard)
    record = {
        "status": "done",
        "index": job.index,
        "config_hash": chash,
        "shard_bytes": shard_bytes,
        "shard_sha256": shard_sha256,
        "sequence": sequence,
        "stats": {
            "dense_poses": len(traj),
            "keyframes_planned": int(len(keys)),
            "dropped_keyframes": stats["dropped_keyframes"],
            "fallback_to_planned": stats["fallbacks"],
            "rejections": stats["rejections"],
            "start_goal_tries": sg.tries,
            "chained_goals": len(route.goals) - 1,
            "path_shaping": None if shaping is None else {
                "shaped": shaping.shaped, "trimmed_end_m": round(shaping.trimmed_end_m, 3),
                "min_clearance_before_m": round(shaping.min_clearance_before_m, 3),
                "min_clearance_after_m": round(shaping.min_clearance_after_m, 3),
                "end_free_view_m": round(min(shaping.end_free_view_m, 1e3), 3)},
            "seconds": round(time.perf_counter() - t0, 3),
        },
    }
    atomic_write_json(shards_dir / job.record_name, record)
    return record


def _skip_record(out: Path, job: SequenceJob, chash: str, reason: str, status: str) -> dict:
    rec = {"status": status, "index": job.index, "config_hash": chash,
           "sequence": {"id": job.sequence_id, "scene_id": job.scene.key}, "reason": reason}
    atomic_write_json(out / SHARD_DIR / job.record_name, rec)
    return rec


def _scene_property_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that state a property of the scene itself (final skips: no valid start/goal,
    no navigable floor, a layout that cannot be built); the procedural
    generator's errors about the config are caught at start-up by check_environment."""
    from .scenes.procedural import SceneGenerationError
    from .sim import NoNavigableArea

    return (NoValidPair, SceneGenerationError, NoNavigableArea)


def run_scene(entry: SceneEntry, jobs: list[SequenceJob], cfg: DatagenConfig, chash: str,
              report: Callable = lambda m: None) -> list[dict]:
    """All pending sequences of one scene. A scene that is unusable by its nature (no valid
    start/goal, a layout that cannot be built) skips its sequences for good; one whose files
    cannot be read or opened is "unavailable" (skipped with the reason, retried by a rerun); a
    sequence without a valid start/goal pair is skipped alone; unexpected errors are recorded as
    "error" (retried by the next run, reported by a non-zero exit)."""
    out = Path(cfg.out)
    (out / SHARD_DIR).mkdir(parents=True, exist_ok=True)
    if entry.problem is not None:
        reason = f"scene could not be read: {entry.problem}"
        return [_skip_record(out, j, chash, reason, "unavailable") for j in jobs]
    try:
        ctx = open_scene_context(entry, cfg)
    except _scene_property_errors() as exc:
        reason = f"scene unusable: {exc}"
        log.warning("scene %s skipped: %s", entry.key, reason)
        return [_skip_record(out, j, chash, reason, "skipped") for j in jobs]
    except Exception as exc:  # unreadable files, a simulator that cannot load them, a bug: retried
        reason = f"scene could not be opened: {type(exc).__name__}: {exc}"
        log.warning("scene %s not generated (a rerun retries it): %s", entry.key, reason)
        return [_skip_record(out, j, chash, reason, "unavailable") for j in jobs]
    records = []
    try:
        for job in jobs:
            try:
                rec = generate_sequence(ctx, job, cfg, out, chash, report)
            except _scene_property_errors() as exc:
                log.warning("sequence %s skipped: %s", job.sequence_id, exc)
                rec = _skip_record(out, job, chash, str(exc), "skipped")
            except OSError as exc:  # the machine's, not the code's (a full disk, a lost mount): one line
                log.error("sequence %s failed: %s", job.sequence_id, exc)
                rec = _skip_record(out, job, chash, f"{type(exc).__name__}: {exc}", "error")
            except Exception as exc:  # a bug or a transient failure: retried by the next run
                log.exception("sequence %s failed", job.sequence_id)
                rec = _skip_record(out, job, chash, f"{type(exc).__name__}: {exc}", "error")
            records.append(rec)
            report(("sequence", entry.key, rec["status"]))
    finally:
        ctx.sim.close()
    return records


# ---------------------------------------------------------------- workers
_QUEUE = None


def _init_worker(q) -> None:
    global _QUEUE
    _QUEUE = q
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    # Ctrl-C reaches the whole process group: the driver handles it (and these workers die
    # with it), so a worker must not print a traceback of its own.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:  # die with the parent (a killed driver must not leave writers behind)
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:
        pass
    # workers only warn; their progress goes to the parent through the queue
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname).1s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", force=True)


def _worker_run_scene(entry, jobs, cfg, chash):
    return run_scene(entry, jobs, cfg, chash, report=_QUEUE.put)


class _Progress:
    """An overall bar (sequences) and one bar per active scene (keyframes of its sequence)."""

    def __init__(self, total: int):
        self.overall = progress(total=total, desc="sequences", position=0, leave=True)
        self.bars: dict[str, object] = {}

    def __call__(self, msg) -> None:
        kind, key = msg[0], msg[1]
        if kind == "total":
            bar = self.bars.get(key)
            if bar is None:
                bar = self.bars[key] = progress(total=msg[2], desc=msg[3], position=len(self.bars) + 1)
            bar.reset(total=msg[2])
            bar.set_description(msg[3])
        elif kind == "advance" and key in self.bars:
            self.bars[key].update(msg[2])
        elif kind == "sequence":
            self.overall.update(1)

    def scene_done(self, key: str) -> None:
        bar = self.bars.pop(key, None)
        if bar is not None:
            bar.close()

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.overall.close()


# ---------------------------------------------------------------- the driver
def config_text(cfg: DatagenConfig) -> str:
    """The YAML `save_config` writes for `cfg`."""
    from omegaconf import OmegaConf

    return OmegaConf.to_yaml(OmegaConf.create(config_to_dict(cfg)))


def _saved_config(path: Path) -> dict | None:
    """config.yaml as a dict, None when absent or unreadable."""
    from omegaconf import OmegaConf

    try:
        d = OmegaConf.to_container(OmegaConf.load(path))
    except Exception:  # absent, unreadable, not YAML: written again
        return None
    return d if isinstance(d, dict) else None


def prepare_output(cfg: DatagenConfig) -> str:
    """Create the dataset folder, record the config; refuse a folder made with another one.

    Writes only what is not there yet: a rerun of a finished dataset, also where it lies at
    another path now (its config.yaml names the old `out`), writes nothing here."""
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out={out}: is a file, not a folder")
    refusal = manifest_mod.other_dataset(out, manifest_mod.GENERATED)  # a converted or foreign dataset
    if refusal:
        raise ConfigError(f"out={refusal}")
    with manifest_mod.writing(out, "a new dataset folder has to be made there", "choose a writable out=... folder"):
        out.mkdir(parents=True, exist_ok=True)  # an existing folder, read-only too: nothing written
    chash = config_hash(hashed_config(cfg))
    run_json = out / "run.json"
    if run_json.is_file():
        try:
            prev = json.loads(run_json.read_text()).get("config_hash")
        except json.JSONDecodeError:
            prev = None
        if prev is not None and prev != chash:
            raise ConfigError(f"{out}: holds a dataset generated with another config (hash {prev}, this one {chash}); "
                              "use a new out=... folder or remove the old one")
    else:
        with manifest_mod.writing(out, "run.json has to be written (a new dataset)"):
            atomic_write_json(run_json, {"config_hash": chash, "generator_version": __version__})
    config_yaml = out / "config.yaml"
    # a resumed or finished run leaves the file as it is (a finished dataset may be read-only);
    # `generate` records this run's out= there once it has sequences to write
    saved = _saved_config(config_yaml)
    if saved is None or without_location(saved) != hashed_config(cfg):
        with manifest_mod.writing(out, "config.yaml has to be written"):
            save_config(cfg, config_yaml)
    return chash


def generate(cfg: DatagenConfig, workers: int = 1, shard_index: int = 0, num_shards: int = 1,
             retry_skipped: bool = False) -> dict:
    """Generate (or finish) the dataset in cfg.out; returns the manifest written at the end.

    shard_index / num_shards: this process handles scenes i with i % num_shards == shard_index
    (cluster array jobs writing to one folder); the manifest lists whatever is finished."""
    check_config(cfg)
    check_environment(cfg)
    if not 0 <= shard_index < num_shards:
        raise ValueError(f"--shard-index {shard_index} must be in [0, --num-shards {num_shards})")
    out = Path(cfg.out)
    scenes = list_scenes(cfg)
    if num_shards > 1 and num_shards > len(scenes):
        # said before anything is written: an array task given no scene would end "no sequences
        # were generated", which reads as a generation failure and not as the split's mistake
        raise ValueError(f"--num-shards {num_shards} is more than the {len(scenes)} scene(s) to generate: "
                         f"array tasks split the scene list (scene i goes to task i % {num_shards}), so some "
                         f"would have none; use --num-shards {len(scenes)} or fewer")
    chash = prepare_output(cfg)
    jobs = plan_jobs(cfg, scenes)
    pending: dict[int, list[SequenceJob]] = {}
    for job in jobs:
        if job.scene.index % num_shards != shard_index:
            continue
        rec = read_record(out, job)
        if retry_skipped and rec is not None and rec.get("status") == "skipped":
            rec = None
        if is_finished(out, job, chash, rec):
            continue
        pending.setdefault(job.scene.index, []).append(job)
    n_pending = sum(len(v) for v in pending.values())
    log.info("%d scenes, %d sequences planned; %d sequences to generate here (%d workers)",
             len(scenes), len(jobs), n_pending, workers)
    if n_pending:  # said now, not after the first scene has been built and rendered
        manifest_mod.check_writable(out, f"{n_pending} sequence(s) have to be generated there")
        config_yaml = out / "config.yaml"
        if config_yaml.read_text() != config_text(cfg):  # this run's out= (the dataset was moved)
            save_config(cfg, config_yaml)
    bars = _Progress(n_pending)
    failures = []
    try:
        if workers <= 1 or len(pending) <= 1:
            for idx, sjobs in pending.items():
                run_scene(sjobs[0].scene, sjobs, cfg, chash, report=bars)
                bars.scene_done(sjobs[0].scene.key)
        else:
            failures = _run_parallel(pending, cfg, chash, workers, bars)
    finally:
        bars.close()
    manifest, written = build_manifest(out, cfg, chash, jobs, keep_location=not n_pending)
    if not n_pending and not written:
        log.info("%s: nothing needed doing (every planned sequence is finished and unchanged); nothing written", out)
    if failures:
        raise RuntimeError(f"{len(failures)} scene job(s) crashed ({'; '.join(failures)}); rerun the same command to finish")
    return manifest


def _run_parallel(pending, cfg, chash, workers, bars) -> list[str]:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    failures = []
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by spawned workers
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(q,))
    try:
        # Workers start while SIGINT is ignored, so they ignore it from their first instruction
        # (a Ctrl-C while they import would print their tracebacks); the driver handles it.
        default_sigint = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            futures = {ex.submit(_worker_run_scene, sjobs[0].scene, sjobs, cfg, chash): sjobs[0].scene.key
                       for sjobs in pending.values()}
        finally:
            signal.signal(signal.SIGINT, default_sigint)
        remaining = set(futures)
        while remaining:
            done, remaining = wait(remaining, timeout=0.2, return_when=FIRST_COMPLETED)
            _drain(q, bars)
            for fut in done:
                key = futures[fut]
                bars.scene_done(key)
                exc = fut.exception()
                if exc is not None:
                    log.error("scene %s: worker failed: %s", key, exc)
                    failures.append(f"{key}: {exc}")
        _drain(q, bars)
    except BaseException:
        # Ctrl-C: stop the running scenes now instead of waiting for them (finished sequences
        # are on disk; a rerun resumes). The executor has no public way to stop its workers
        # before Python 3.14 (terminate_workers), hence its process table.
        for proc in list(ex._processes.values()):
            proc.terminate()
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)
    return failures


def _drain(q, bars) -> None:
    while True:
        try:
            bars(q.get_nowait())
        except queue_mod.Empty:
            return


# ---------------------------------------------------------------- manifest
def keep_recorded_location(out: Path, manifest: Manifest) -> None:
    """Give `manifest` the `out` / `scenes.cache_dir` of the manifest on disk when that one
    differs from it in nothing else: a dataset that lies at another path now (moved, copied,
    mounted read-only) is unchanged, and is not rewritten to say where it lies."""
    try:
        old = manifest_mod.read(out).config
    except manifest_mod.ManifestError:
        return
    if not isinstance(old, dict) or without_location(old) != without_location(manifest.config):
        return
    config = json.loads(json.dumps(manifest.config))
    config["out"] = old.get("out")
    config["scenes"]["cache_dir"] = (old.get("scenes") or {}).get("cache_dir")
    manifest.config = config


def build_manifest(out: Path, cfg: DatagenConfig, chash: str, jobs: list[SequenceJob] | None = None,
                   keep_location: bool = False) -> tuple[dict, bool]:
    """Rebuild and write `manifest.json` from the records in `out/shards` that match this
    config (and, when the plan is known, are the records of its jobs); returns (the manifest,
    whether the file was written: not when it already held it). A done-record whose shard
    is missing or has another size (another array job's, damaged since) is left out and logged:
    the manifest is then not complete, and a rerun of that job regenerates it.
    keep_location: a run that wrote nothing else keeps the recorded out= (keep_recorded_location)."""
    manifest, damaged = manifest_from_records(out, cfg, chash, jobs, verify_sha256=False)
    for shard, ids, problem in damaged:
        log.warning("%s: %s; sequence %s left out of the manifest (rerun to regenerate it)",
                    Path(out) / SHARD_DIR / shard, problem, ids)
    if keep_location:
        keep_recorded_location(out, manifest)
    written = manifest_mod.write(out, manifest)
    return read_manifest(out), written


def manifest_from_records(out: Path, cfg: DatagenConfig, chash: str, jobs: list[SequenceJob] | None,
                          verify_sha256: bool) -> tuple[Manifest, list[tuple[str, str, str]]]:
    """(the manifest the records describe, [(shard, sequence id, problem)] of the done-records
    whose shard is missing or damaged: by size, and by sha256 when verify_sha256)."""
    out = Path(out)
    by_name = {j.record_name: j for j in jobs} if jobs is not None else None
    sequences, skipped, errors, digests, damaged = [], [], [], {}, []
    for path in sorted((out / SHARD_DIR).glob("*.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError):
            log.warning("%s: unreadable record, ignored", path)
            continue
        if not isinstance(rec, dict) or rec.get("config_hash") != chash:
            continue
        if by_name is not None and (path.name not in by_name or not record_matches(rec, by_name[path.name])):
            continue
        status, seq = rec.get("status"), rec.get("sequence") or {}
        if status == "done":
            problem = shard_damage(out / SHARD_DIR / seq["shard"], rec.get("shard_bytes"),
                                   rec.get("shard_sha256") if verify_sha256 else None)
            if problem:
                damaged.append((seq["shard"], seq.get("id", path.stem), problem))
                continue
            sequences.append(seq)
            if rec.get("shard_sha256") is not None:
                digests[seq["shard"]] = {"bytes": rec.get("shard_bytes"), "sha256": rec["shard_sha256"]}
        elif status in ("skipped", "unavailable"):
            skipped.append(SkippedEntry(seq.get("scene_id"), seq.get("id"), rec.get("reason", ""),
                                        retried=status == "unavailable"))
        elif status == "error":
            errors.append(ErrorEntry(seq.get("id", path.stem), rec.get("reason", "")))
    sequences.sort(key=lambda s: s["index"])
    planned = len(jobs) if jobs is not None else None
    final = len(sequences) + sum(not s.retried for s in skipped)
    manifest = Manifest(
        generator={"name": manifest_mod.GENERATED, "version": __version__},
        config=config_to_dict(cfg),
        config_hash=chash,
        seed=cfg.seed,
        split=cfg.split,
        source={"backend": cfg.sim.backend, "scenes": cfg.scenes.source,
                "root": cfg.scenes.root if cfg.scenes.source == "hm3d" else None,
                "scene_split": cfg.scenes.split if cfg.scenes.source == "hm3d" else None,
                "presets": list(cfg.scenes.presets) if cfg.scenes.source == "procedural" else None,
                "metric": True},  # metric for HM3D too, by decision: see datagen.config.ScenesConfig
        metric=True,
        sequences=[SequenceEntry.from_dict(s, f"{out / SHARD_DIR}: record of {s.get('id')}") for s in sequences],
        skipped=skipped,
        errors=errors,
        planned_sequences=planned,
        complete=planned is not None and final == planned,
        extra={"shard_digests": {k: digests[k] for k in sorted(digests)}} if digests else {},
    )
    return manifest, damaged


def merge_records(dataset_dir) -> tuple[dict, bool]:
    """Rebuild the manifest of a folder from its records (after array jobs wrote into it);
    returns (the manifest, whether manifest.json was written: not when it already held it,
    also where the dataset lies at another path now).

    Every finished shard is checked by size and sha256 first, and the manifest on disk must
    keep every sequence it lists: a missing or damaged shard, or a listed sequence whose record
    is gone, raises DatasetDamaged (one line naming it) and the manifest is left as it was, so
    a finished dataset is never rewritten with a sequence missing."""
    from slamformer.core.config import load_config

    from .config import DatagenConfig

    out = Path(dataset_dir)
    cfg = load_config(DatagenConfig, out / "config.yaml", [f"out={out}"])
    chash = config_hash(hashed_config(cfg))
    try:
        jobs = plan_jobs(cfg, list_scenes(cfg))
    except Exception as exc:  # e.g. the HM3D root is not mounted here: totals only
        log.warning("cannot list the scenes (%s); the manifest will not say whether the run is complete", exc)
        jobs = None
    manifest, damaged = manifest_from_records(out, cfg, chash, jobs, verify_sha256=True)
    if damaged:
        raise manifest_mod.DatasetDamaged(manifest_mod.damaged_line(out, damaged, manifest))
    manifest_mod.check_nothing_lost(out, manifest)
    keep_recorded_location(out, manifest)
    written = manifest_mod.write(out, manifest)
    return read_manifest(out), written
