"""A SLAM run shown in rerun as it goes (`python -m slamformer.slam ... viewer=rerun`,
`viewer.save=run.rrd`; the `viz` extra). The runner calls `SLAMViewer.keyframe` for every new
keyframe (heads on its frontend map tokens: the pose, depth and points the frontend has for it
at that moment), `refined` after every backend pass (all poses re-read from the refined map)
and `finish` with the final result; nothing of this runs, and rerun is not imported, without a
viewer.

Entities (`world` is the network's frame: camera 0's OpenCV axes, x right, y down, z forward):

    world                              ViewCoordinates RDF (static)
    world/camera                       the newest keyframe: Transform3D (cam2world) + Pinhole (its K)
    world/camera/image                 its RGB at the network resolution (JPEG), one row per keyframe
    world/camera/depth                 its z-depth (network scale)
    world/keyframes/kf_NNNNNN          keyframe N's pose (Transform3D); re-logged after each backend
                                       pass and at the end with the poses trajectory.txt holds
    world/keyframes/kf_NNNNNN/frustum  its camera (Pinhole: K, drawn as a frustum)
    world/keyframes/kf_NNNNNN/points   its confident points in its own camera frame (so they move
                                       with its pose; not under the Pinhole, which would make them
                                       2D): the growing cloud; cleared at the end
    world/trajectory                   the camera centres so far; at the end those of trajectory.txt
    world/map                          at the end: the points of points.ply (a random subset of
                                       viewer.max_map_points beyond that)

Timeline `frame`: the input frame index of the keyframe being logged; the final state at
frame = the number of frames taken. `training.evaluate` adds `evaluation/` (the dataset's world):
`groundtruth` and `estimate` (Sim(3)-aligned) trajectories with a frustum per keyframe, and
the ground-truth points. Imports numpy (rerun through slamformer.core.viewer, lazily).
"""
from __future__ import annotations

import logging

import numpy as np

from slamformer.core.viewer import open_stream, pinhole, transform

log = logging.getLogger(__name__)

APP_ID = "slamformer"
KEYFRAME_COLOR = (255, 140, 0)
CAMERA_COLOR = (255, 0, 0)
GT_COLOR = (40, 40, 40)
ESTIMATE_COLOR = (220, 30, 30)


def keyframe_entity(k: int) -> str:
    return f"world/keyframes/kf_{k:06d}"


def _median_depth(local_points: np.ndarray) -> float:
    z = local_points[..., 2]
    z = z[np.isfinite(z) & (z > 0)]
    return float(np.median(z)) if z.size else 1.0


def blueprint(rr, evaluation: bool = False):
    import rerun.blueprint as rrb
    views = [rrb.Spatial3DView(origin="world", name="SLAM (network frame)")]
    if evaluation:
        views.append(rrb.Spatial3DView(origin="evaluation", name="vs ground truth (Sim(3)-aligned)"))
    side = rrb.Vertical(rrb.Spatial2DView(origin="world/camera", contents="$origin/image", name="keyframe"),
                        rrb.Spatial2DView(origin="world/camera", contents="$origin/depth", name="depth"))
    return rrb.Blueprint(rrb.Horizontal(*views, side, column_shares=[3] * len(views) + [1]), collapse_panels=True)


class SLAMViewer:
    """One SLAM run's recording; `close()` flushes it (and, serving, waits for Ctrl-C)."""

    def __init__(self, cfg, name: str = "slam", conf_percentile: float = 15.0, evaluation: bool = False) -> None:
        from slamformer.core.viewer import require_rerun
        rr = require_rerun()
        self.cfg = cfg
        self.conf_percentile = conf_percentile
        self.stream = open_stream(APP_ID, save=cfg.save, live=cfg.live, url=cfg.url, grpc_port=cfg.grpc_port,
                                  web_port=cfg.web_port, blueprint=blueprint(rr, evaluation), name=name)
        self.rr, self.rec = rr, self.stream.rec
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self.poses: list[np.ndarray] = []     # latest known cam2world per keyframe
        self.frames: list[int] = []           # input frame index per keyframe
        self.plane: list[float] = []          # frustum size per keyframe (a share of its median depth)

    # ------------------------------------------------------------------ live
    def _time(self, frame: int) -> None:
        self.rec.set_time("frame", sequence=int(frame))

    def keyframe(self, k: int, frame: int, timestamp: float, colors: np.ndarray, pred: dict) -> None:
        """Keyframe k (input frame `frame`) as the frontend sees it now: pred holds its
        cam2world (4, 4), local_points (h, w, 3), conf (h, w) and K (3, 3)."""
        rr, rec = self.rr, self.rec
        T, local, conf, K = (np.asarray(pred[key], dtype=np.float64 if key in ("cam2world", "K") else np.float32)
                             for key in ("cam2world", "local_points", "conf", "K"))
        h, w = local.shape[:2]
        depth = _median_depth(local)
        if k == len(self.poses):
            self.poses.append(T)
            self.frames.append(int(frame))
            self.plane.append(0.15 * depth)
        else:
            self.poses[k] = T
        self._time(frame)
        rec.log("world/camera", transform(rr, T), pinhole(rr, K, w, h, plane=0.3 * depth, color=CAMERA_COLOR))
        rec.log("world/camera/image", rr.Image(np.ascontiguousarray(colors, dtype=np.uint8)).compress(jpeg_quality=90))
        rec.log("world/camera/depth", rr.DepthImage(np.where(np.isfinite(local[..., 2]), local[..., 2], 0).astype(np.float16),
                                                    meter=1.0))
        rec.log(keyframe_entity(k), transform(rr, T))
        rec.log(f"{keyframe_entity(k)}/frustum", pinhole(rr, K, w, h, plane=self.plane[k], color=KEYFRAME_COLOR))
        pts, cols = self._confident(local, conf, colors, k)
        rec.log(f"{keyframe_entity(k)}/points", rr.Points3D(pts, colors=cols))
        self._trajectory()
        rec.log("log", rr.TextLog(f"keyframe {k} = frame {frame} (t = {timestamp:.3f})"))

    def _confident(self, local, conf, colors, k):
        c = conf.reshape(-1)
        p = local.reshape(-1, 3)
        ok = np.isfinite(c) & np.isfinite(p).all(axis=1)
        if self.conf_percentile > 0 and ok.any():
            ok &= c >= np.percentile(c[ok], self.conf_percentile)
        idx = np.flatnonzero(ok)
        if len(idx) > self.cfg.points_per_keyframe:
            idx = np.sort(np.random.default_rng(k).choice(idx, self.cfg.points_per_keyframe, replace=False))
        return p[idx], colors.reshape(-1, 3)[idx]

    def _trajectory(self, positions: np.ndarray | None = None) -> None:
        xyz = np.stack([T[:3, 3] for T in self.poses]) if positions is None else positions
        if len(xyz) >= 2:
            self.rec.log("world/trajectory", self.rr.LineStrips3D([xyz], colors=[KEYFRAME_COLOR]))

    def refined(self, cam2world: np.ndarray) -> None:
        """After a backend pass: every keyframe's pose from the refined map (at the newest keyframe's time)."""
        self._time(self.frames[-1])
        for k, T in enumerate(np.asarray(cam2world, dtype=np.float64)):
            self.poses[k] = T
            self.rec.log(keyframe_entity(k), transform(self.rr, T))
        self._trajectory()
        self.rec.log("log", self.rr.TextLog(f"backend pass over {len(cam2world)} keyframes: poses refined"))

    # ------------------------------------------------------------------ end
    def finish(self, result, output_cfg) -> None:
        """The final state, one frame after the last: the result's keyframe poses and K, the
        trajectory and the map exactly as `slamformer.slam.outputs.write_outputs` writes them."""
        from slamformer.slam.outputs import confident_points, voxel_downsample
        rr, rec = self.rr, self.rec
        self.final_frame = int(result.stats["frames"])
        self._time(self.final_frame)
        h, w = result.image_size
        for k, T in enumerate(result.cam2world):
            if k >= len(self.plane):  # no live log of it (a viewer attached late)
                self.plane.append(0.15 * _median_depth(result.local_points[k]))
                self.frames.append(int(result.frame_indices[k]))
                self.poses.append(T)
            self.poses[k] = T
            rec.log(keyframe_entity(k), transform(rr, T))
            rec.log(f"{keyframe_entity(k)}/frustum", pinhole(rr, result.K[k], w, h, plane=self.plane[k], color=KEYFRAME_COLOR))
            rec.log(f"{keyframe_entity(k)}/points", rr.Clear(recursive=False))
        traj = result.frames["cam2world"] if output_cfg.per_frame_poses and result.frames is not None else result.cam2world
        self._trajectory(np.asarray(traj)[:, :3, 3])
        pts, cols = confident_points(result.points, result.conf, result.colors, output_cfg.conf_percentile)
        pts, cols = voxel_downsample(pts, cols, output_cfg.voxel_size_m)
        if len(pts) > self.cfg.max_map_points:
            log.info("viewer: the map shows %d of its %d points (viewer.max_map_points)", self.cfg.max_map_points, len(pts))
            idx = np.sort(np.random.default_rng(0).choice(len(pts), self.cfg.max_map_points, replace=False))
            pts, cols = pts[idx], cols[idx]
        rec.log("world/map", rr.Points3D(pts, colors=cols))
        rec.log("log", rr.TextLog(f"final: {len(result.cam2world)} keyframes, {len(pts)} map points"))

    def evaluation(self, gt_cam2world: np.ndarray, aligned_cam2world: np.ndarray | None, K: np.ndarray, size,
                   gt_points: np.ndarray | None = None) -> None:
        """training.evaluate: the keyframes' ground truth and the Sim(3)-aligned estimate in
        the dataset's world (`evaluation/`), at the final time. K (n, 3, 3) and size (w, h):
        the dataset's cameras."""
        rr, rec = self.rr, self.rec
        self._time(getattr(self, "final_frame", self.frames[-1] + 1 if self.frames else 0))
        rec.log("evaluation", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)  # generated datasets: world Y-up
        w, h = size
        span = np.ptp(gt_cam2world[:, :3, 3], axis=0).max() if len(gt_cam2world) > 1 else 1.0
        plane = max(0.02 * float(span), 1e-3)
        for name, poses, color in (("groundtruth", gt_cam2world, GT_COLOR), ("estimate", aligned_cam2world, ESTIMATE_COLOR)):
            if poses is None:
                continue
            rec.log(f"evaluation/{name}", rr.LineStrips3D([poses[:, :3, 3]], colors=[color]))
            for k, T in enumerate(poses):
                rec.log(f"evaluation/{name}/kf_{k:06d}", transform(rr, T), pinhole(rr, K[k], w, h, plane=plane, color=color))
        if gt_points is not None and len(gt_points):
            pts = gt_points
            if len(pts) > self.cfg.max_map_points:
                pts = pts[np.sort(np.random.default_rng(0).choice(len(pts), self.cfg.max_map_points, replace=False))]
            rec.log("evaluation/groundtruth_points", rr.Points3D(pts, colors=[(120, 120, 120)]))

    def close(self) -> None:
        self.stream.close()
