"""The streaming SLAM runner: a `SLAM` object fed frame by frame that holds all its state
(keyframes, frontend map tokens, KV cache, pruning orders); nothing is stored on the model, so
two runs can share one model.

Per frame (OFFICIAL_SLAM.md 2-4): the first frame is a keyframe; every later frame goes
through the keyframe test (`slamformer.slam.keyframes`); the second keyframe initialises the
frontend jointly with the first; each later keyframe is one frontend step on the cache (its
K/V appended). After every T-th keyframe, and once at the end, the backend refines all
keyframes' frontend map tokens with full attention (optionally KV-pruned) and its K/V replace
the cache. The final outputs are the heads on the last backend pass (or, with the backend off,
on the frontend map tokens).

Optional per-frame poses: a non-keyframe's pose is measured relative to the last keyframe in
the current cache's frame (a camera-only frontend pass on the cache, nothing appended; before
the frontend is initialised, the keyframe test's pair pass) and composed with that keyframe's
final pose at the end.

A viewer (`slamformer.slam.viewer.SLAMViewer`, `cfg.viewer`) is given each keyframe as the
frontend maps it (the heads on its new map tokens: one extra head pass per keyframe), the
refined poses after each backend pass and the final result; without one none of this runs.
Imports torch, numpy and the model modules; never `datagen` or `training`.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from slamformer.model import SLAMFormer
from slamformer.slam import keyframes, passes, pruning
from slamformer.slam.config import SLAMConfig, validate
from slamformer.slam.images import preprocess
from slamformer.streaming import KVCache

log = logging.getLogger(__name__)


class InputError(ValueError):
    """A frame the runner cannot take (wrong type, size differing from the first frame)."""


@dataclass
class FrameInfo:
    index: int
    timestamp: float
    is_keyframe: bool
    keyframe_count: int
    distance: float = 0.0


@dataclass
class SLAMResult:
    """Final outputs, keyframes only unless noted; numpy on the CPU. Poses are cam2world in
    the network's own world frame and scale."""
    frame_indices: np.ndarray        # (n,) input-frame index of each keyframe
    timestamps: np.ndarray           # (n,) float64
    cam2world: np.ndarray            # (n, 4, 4) float64
    points: np.ndarray               # (n, h, w, 3) float32 world points
    local_points: np.ndarray         # (n, h, w, 3) float32 camera-frame points
    conf: np.ndarray                 # (n, h, w) float32
    colors: np.ndarray               # (n, h, w, 3) uint8 RGB of the network input
    K: np.ndarray                    # (n, 3, 3) intrinsics estimated from local points (network resolution)
    image_size: tuple[int, int]      # (h, w) network resolution
    input_size: tuple[int, int]      # (H, W) of the input frames
    frames: dict | None              # per-frame trajectory {"indices", "timestamps", "cam2world"} or None
    frontend: dict | None            # heads on the frontend map tokens ({"cam2world", ...}) or None
    stats: dict = field(default_factory=dict)


def estimate_intrinsics(local_points: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """Pinhole K per frame from camera-frame points (n, h, w, 3), principal point at the
    image centre: f minimises sum w (u - cx - f X/Z)^2 + (v - cy - f Y/Z)^2, w = conf rank."""
    n, h, w, _ = local_points.shape
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.zeros((n, 3, 3))
    for i in range(n):
        X, Y, Z = (local_points[i, ..., j].astype(np.float64) for j in range(3))
        ok = Z > 1e-6
        a, b = X[ok] / Z[ok], Y[ok] / Z[ok]
        wts = np.clip(conf[i][ok].astype(np.float64), 0, None) + 1e-6
        denom = (wts * (a * a + b * b)).sum()
        f = float((wts * ((u[ok] - cx) * a + (v[ok] - cy) * b)).sum() / denom) if denom > 0 else float("nan")
        out[i] = [[f, 0, cx], [0, f, cy], [0, 0, 1]]
    return out


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {name!r} asked for, but CUDA is not available")
    return dev


class SLAM:
    """SLAM(model, cfg).add_frame(rgb, timestamp) ... .finish() -> SLAMResult."""

    def __init__(self, model: SLAMFormer, cfg: SLAMConfig | None = None, viewer=None) -> None:
        """Runs on the model's device and leaves the model as it is (no .eval(), no .to():
        the network has no dropout or batch norm, and a trainer may be holding it); the CLIs
        move the model to `cfg.device` first (`resolve_device`).

        `viewer`: a `slamformer.slam.viewer.SLAMViewer` the caller opened and closes; None with
        `cfg.viewer.kind=rerun` opens one from `cfg.viewer` (closed by `finish()`)."""
        self.cfg = validate(cfg or SLAMConfig())
        self._owns_viewer = viewer is None and self.cfg.viewer.kind != "none"
        if self._owns_viewer:
            from slamformer.slam.viewer import SLAMViewer
            viewer = SLAMViewer(self.cfg.viewer, conf_percentile=self.cfg.output.conf_percentile)
        self.viewer = viewer
        self.viewer_seconds = 0.0                    # extra head passes and logging for the viewer
        self.model = model
        self.device = next(model.parameters()).device
        c = model.config
        self.patch, self.num_registers = c.patch_size, c.num_register_tokens
        self.dtype = getattr(torch, self.cfg.dtype)
        # state
        self.num_frames = 0                          # frames taken (after stride)
        self._seen = 0                               # frames offered (before stride)
        self.input_size: tuple[int, int] | None = None
        self.image_size: tuple[int, int] | None = None
        self.keyframe_frames: list[int] = []
        self.keyframe_timestamps: list[float] = []
        self.keyframe_colors: list[torch.Tensor] = []  # uint8 (h, w, 3) on the CPU
        self._last_keyframe: torch.Tensor | None = None  # (3, h, w) on the device
        self.map_tokens: list[torch.Tensor] = []     # frontend map tokens, (1, 1, P, 2C) each
        self.cache: KVCache | None = None
        self._orders: list[torch.Tensor | None] = []  # greedy max-min order per keyframe
        self.backend_map_tokens: torch.Tensor | None = None
        self.backend_passes = 0
        self.backend_keyframes: list[int] = []       # keyframe count at each backend pass
        self.cache_tokens: list[tuple[int, int]] = []  # (keyframes, cached tokens) after each change
        self._ref_pose: torch.Tensor | None = None   # last keyframe's pose in the current cache frame
        self._frame_records: list[tuple[int, float, int, torch.Tensor]] = []
        self.times = {"detect": 0.0, "frontend": 0.0, "backend": 0.0, "heads": 0.0}
        self.frontend_latency: list[float] = []      # seconds per frontend pass (init = 1 entry)
        self.backend_latency: list[float] = []
        self._finished = False

    # ------------------------------------------------------------------ helpers
    @property
    def num_keyframes(self) -> int:
        return len(self.keyframe_frames)

    def _context(self):
        enabled = self.device.type == "cuda" and self.dtype != torch.float32
        return torch.autocast(self.device.type, dtype=self.dtype, enabled=enabled)

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def _timed(self, stage: str, fn, *args):
        self._sync()
        t0 = time.perf_counter()
        out = fn(*args)
        self._sync()
        dt = time.perf_counter() - t0
        self.times[stage] += dt
        return out, dt

    @property
    def _need_ref(self) -> bool:
        return self.cfg.output.per_frame_poses

    # ------------------------------------------------------------------ frames
    def add_frame(self, rgb: np.ndarray, timestamp: float | None = None, name: str | None = None) -> FrameInfo | None:
        """Feed one RGB uint8 (H, W, 3) frame. Returns what happened to it, or None when
        the stride skips it. `name` (e.g. the file) is used in error messages."""
        if self._finished:
            raise RuntimeError("finish() was called; start a new SLAM object for a new sequence")
        where = name or f"frame {self._seen}"
        self._seen += 1
        if (self._seen - 1) % self.cfg.stride:
            return None
        if self.cfg.max_frames and self.num_frames >= self.cfg.max_frames:
            return None
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise InputError(f"{where}: expected an RGB uint8 (H, W, 3) image, got {rgb.dtype} {rgb.shape}")
        if self.input_size is None:
            self.input_size = rgb.shape[:2]
        elif rgb.shape[:2] != self.input_size:
            raise InputError(f"{where}: image size {rgb.shape[1]}x{rgb.shape[0]} differs from the first "
                             f"frame's {self.input_size[1]}x{self.input_size[0]} (mixed image sizes)")
        index = self.num_frames
        self.num_frames += 1
        timestamp = float(index if timestamp is None else timestamp)
        try:
            image = preprocess(rgb, self.cfg.image_width, self.patch)
        except ValueError as e:
            raise InputError(f"{where}: {e}") from None
        self.image_size = tuple(image.shape[-2:])
        image = image.to(self.device)
        with torch.inference_mode(), self._context():
            if not self.keyframe_frames:
                self._add_keyframe(image, index, timestamp)
                return FrameInfo(index, timestamp, True, self.num_keyframes)
            if self.cfg.keyframe.mode == "all":
                decision = None
            else:
                pair = torch.stack([self._last_keyframe, image])[None]
                poses, _ = self._timed("detect", passes.pair_camera_poses, self.model, pair)
                decision = keyframes.decide(poses[0, 0], poses[0, 1], self.cfg.keyframe.tau, self.cfg.keyframe.rotation_deg)
            if decision is None or decision.is_keyframe:
                self._add_keyframe(image, index, timestamp)
                return FrameInfo(index, timestamp, True, self.num_keyframes, decision.distance if decision else 0.0)
            if self._need_ref:
                self._record_non_keyframe(image, index, timestamp, decision.relative_pose)
            return FrameInfo(index, timestamp, False, self.num_keyframes, decision.distance)

    def _add_keyframe(self, image: torch.Tensor, index: int, timestamp: float) -> None:
        self.keyframe_frames.append(index)
        self.keyframe_timestamps.append(timestamp)
        self.keyframe_colors.append((image.permute(1, 2, 0) * 255).round().to(torch.uint8).cpu())
        previous, self._last_keyframe = self._last_keyframe, image
        self._orders.append(None)
        n = self.num_keyframes
        if self._need_ref:
            self._frame_records.append((index, timestamp, n - 1, torch.eye(4, dtype=torch.float64)))
        if n == 1:
            return  # nothing runs for the first keyframe (demo.py:235-236)
        if n == 2:
            self._frontend(torch.stack([previous, image])[None], None)
        else:
            self._frontend(image[None, None], self.cache)
        if self.cfg.backend.enabled and n % self.cfg.backend.every == 0:
            self._backend()

    def _frontend(self, images: torch.Tensor, cache: KVCache | None) -> None:
        (map_tokens, kv), dt = self._timed("frontend", passes.decode_step, self.model, images, cache)
        self.frontend_latency.append(dt)
        n_new, P = map_tokens.shape[1], map_tokens.shape[2]
        self.cache = KVCache.from_kv(kv, n_new, P, self.image_size) if cache is None else cache.append(kv, n_new, P)
        self.map_tokens.extend(map_tokens[:, i:i + 1] for i in range(n_new))
        self.cache_tokens.append((self.num_keyframes, self.cache.num_tokens))
        if self._need_ref:
            self._ref_pose = passes.camera_poses(self.model, map_tokens[:, -1:], self.image_size)[0, 0].double().cpu()
        if self.viewer is not None:
            self._show_keyframes(map_tokens)

    def _show_keyframes(self, map_tokens: torch.Tensor) -> None:
        """The viewer's live log of the keyframes just mapped: heads on their frontend map tokens."""
        t0 = time.perf_counter()
        out = passes.predict_chunked(self.model, map_tokens, self.image_size, self.cfg.head_chunk)
        first = len(self.map_tokens) - map_tokens.shape[1]
        local, conf = out["local_points"][0].numpy(), out["conf"][0].numpy()
        K = estimate_intrinsics(local, conf)
        for i in range(map_tokens.shape[1]):
            k = first + i
            self.viewer.keyframe(k, self.keyframe_frames[k], self.keyframe_timestamps[k], self.keyframe_colors[k].numpy(),
                                 {"cam2world": out["camera_poses"][0, i].double().numpy(), "local_points": local[i],
                                  "conf": conf[i], "K": K[i]})
        self.viewer_seconds += time.perf_counter() - t0

    def _backend(self) -> None:
        tokens = torch.cat(self.map_tokens, dim=1)
        n, P = tokens.shape[1], tokens.shape[2]
        cfg = self.cfg.pruning
        if cfg.schedule == "none":
            def run():
                C = self.model.config.dim
                rope = self.model.rope_tables(self.image_size, tokens.device)
                out, kv = self.model.decoder.forward_cached(tokens[..., :C], rope, None)
                return out, KVCache.from_kv(kv, n, P, self.image_size)
        else:
            hw = P - self.num_registers
            k = pruning.kept_patch_tokens(pruning.retention_ratio(cfg.schedule, n, cfg.gamma, cfg.pool_frames), hw)

            def run():
                C = self.model.config.dim
                for i in range(n):
                    if self._orders[i] is None or self._orders[i].numel() < k:
                        self._orders[i] = pruning.greedy_maxmin_order(tokens[0, i, self.num_registers:, :C], k)
                keep = pruning.backend_keep_index(self._orders[:n], k, self.num_registers, P)
                return passes.pruned_backend(self.model, tokens, self.image_size, keep)
        (out, cache), dt = self._timed("backend", run)
        self.backend_latency.append(dt)
        self.backend_map_tokens, self.cache = out, cache
        self.backend_passes += 1
        self.backend_keyframes.append(n)
        self.cache_tokens.append((n, cache.num_tokens))
        if self._need_ref:
            self._ref_pose = passes.camera_poses(self.model, out[:, -1:], self.image_size)[0, 0].double().cpu()
        if self.viewer is not None:
            t0 = time.perf_counter()
            self.viewer.refined(passes.camera_poses(self.model, out, self.image_size)[0].double().cpu().numpy())
            self.viewer_seconds += time.perf_counter() - t0

    def _record_non_keyframe(self, image: torch.Tensor, index: int, timestamp: float, pair_relative: torch.Tensor) -> None:
        ref = self.num_keyframes - 1
        if self.cache is None:
            relative = pair_relative  # only the first keyframe exists: the pair pass is all we have
        else:
            def run():
                map_tokens, _ = passes.decode_step(self.model, image[None, None], self.cache)
                return passes.camera_poses(self.model, map_tokens, self.image_size)[0, 0].double().cpu()
            pose, _ = self._timed("frontend", run)
            relative = torch.linalg.solve(self._ref_pose, pose)
        self._frame_records.append((index, timestamp, ref, relative))

    # ------------------------------------------------------------------ end
    def finish(self) -> SLAMResult:
        if self._finished:
            raise RuntimeError("finish() was already called")
        if not self.keyframe_frames:
            raise InputError("no frames were given")
        with torch.inference_mode(), self._context():
            if self.cache is None:  # a single keyframe: map it on its own
                self._frontend(self._last_keyframe[None, None], None)
            if self.cfg.backend.enabled and (self.backend_passes == 0 or self.backend_keyframes[-1] != self.num_keyframes):
                self._backend()
            final_tokens = self.backend_map_tokens if self.cfg.backend.enabled else torch.cat(self.map_tokens, dim=1)
            out, _ = self._timed("heads", passes.predict_chunked, self.model, final_tokens, self.image_size, self.cfg.head_chunk)
            frontend = None
            if self.cfg.output.frontend_outputs:
                fe = passes.predict_chunked(self.model, torch.cat(self.map_tokens, dim=1), self.image_size, self.cfg.head_chunk)
                frontend = {"cam2world": fe["camera_poses"][0].double().numpy(), "points": fe["points"][0].numpy(),
                            "local_points": fe["local_points"][0].numpy(), "conf": fe["conf"][0].numpy()}
        self._finished = True
        cam2world = out["camera_poses"][0].double().numpy()
        local_points = out["local_points"][0].numpy()
        conf = out["conf"][0].numpy()
        frames = None
        if self.cfg.output.per_frame_poses:
            recs = sorted(self._frame_records, key=lambda r: r[0])
            frames = {"indices": np.array([r[0] for r in recs]), "timestamps": np.array([r[1] for r in recs], dtype=np.float64),
                      "cam2world": np.stack([cam2world[r[2]] @ r[3].numpy() for r in recs])}
        result = SLAMResult(
            frame_indices=np.array(self.keyframe_frames), timestamps=np.array(self.keyframe_timestamps, dtype=np.float64),
            cam2world=cam2world, points=out["points"][0].numpy(), local_points=local_points, conf=conf,
            colors=torch.stack(self.keyframe_colors).numpy(), K=estimate_intrinsics(local_points, conf),
            image_size=tuple(self.image_size), input_size=tuple(self.input_size), frames=frames, frontend=frontend,
            stats=self.stats())
        if self.viewer is not None:
            t0 = time.perf_counter()
            self.viewer.finish(result, self.cfg.output)
            self.viewer_seconds += time.perf_counter() - t0
            result.stats["viewer_seconds"] = self.viewer_seconds  # not in the stages' times (nor FPS)
            if self._owns_viewer:
                self.viewer.close()
        return result

    def stats(self) -> dict:
        total = sum(self.times.values())
        peak = None
        if self.device.type == "cuda":
            peak = torch.cuda.max_memory_allocated(self.device)
        return {
            "frames": self.num_frames, "keyframes": self.num_keyframes, "backend_passes": self.backend_passes,
            "fps": self.num_frames / total if total > 0 else None,
            "seconds": dict(self.times, total=total),
            "stage_fps": {k: (self.num_frames / v if v > 0 else None) for k, v in self.times.items()},
            "frontend_latency_s_mean": float(np.mean(self.frontend_latency)) if self.frontend_latency else None,
            "backend_latency_s": list(self.backend_latency),
            "cache_tokens": self.cache.num_tokens if self.cache is not None else 0,
            "cache_tokens_history": [list(x) for x in self.cache_tokens],
            "peak_gpu_memory_bytes": peak,
            "device": str(self.device),
        }
