"""datagen.trajectory: planned waypoints -> camera poses and keyframes (pure geometry)."""
import numpy as np
import pytest

from datagen.config import TrajectoryConfig
from datagen.trajectory import look_rotation, plan_camera_trajectory, resample_polyline, select_keyframes
from slamformer.core.geometry import rotation_angle_deg


def test_look_rotation_is_opencv_camera():
    rng = np.random.default_rng(0)
    yaw, pitch, roll = rng.uniform(-3, 3, 50), rng.uniform(-1, 1, 50), rng.uniform(-0.5, 0.5, 50)
    R = look_rotation(yaw, pitch, roll)
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    # optical axis (camera z) points along yaw/pitch; yaw 0 looks along +z, yaw 90 deg along +x
    z = R[:, :, 2]
    assert np.allclose(z, np.stack([np.cos(pitch) * np.sin(yaw), np.sin(pitch), np.cos(pitch) * np.cos(yaw)], 1))
    R0 = look_rotation(0.0, 0.0, 0.0)
    assert np.allclose(R0[:, 1], [0, -1, 0])  # image down = world down
    assert np.allclose(R0[:, 0], [-1, 0, 0])  # looking along +z with y up, right is -x
    # roll turns the image about the optical axis only
    Rr = look_rotation(0.3, 0.2, 0.25)
    assert np.allclose(Rr[:, 2], look_rotation(0.3, 0.2, 0.0)[:, 2])
    assert np.isclose(rotation_angle_deg(look_rotation(0.3, 0.2, 0.0).T @ Rr), np.degrees(0.25))


def test_resample_polyline_fixed_step():
    pts = np.array([[0, 0, 0], [3, 0, 0], [3, 0, 4.05]], float)
    out, s = resample_polyline(pts, 0.1)
    assert np.allclose(np.diff(s)[:-1], 0.1)
    assert np.isclose(s[-1], 7.05) and np.allclose(out[-1], pts[-1]) and np.allclose(out[0], pts[0])
    # resampled points lie on the polyline: x == 3 or z == 0
    assert np.all(np.isclose(out[:, 0], 3) | np.isclose(out[:, 2], 0))
    with pytest.raises(ValueError):
        resample_polyline(pts[:1], 0.1)


def _cfg(**kw):
    base = dict(step_m=0.02, height_jitter_m=0.05, pitch_jitter_deg=2.0, look_around_every_m=0.0)
    base.update(kw)
    return TrajectoryConfig(**base)


def _yaw(T):
    z = T[:, :3, 2]
    return np.unwrap(np.arctan2(z[:, 0], z[:, 2]))


def test_trajectory_follows_path_with_bounded_yaw_rate_and_height():
    way = np.array([[0, 0, 0], [0, 0, 5], [5, 0, 5], [5, 0, 10]], float)
    cfg = _cfg(max_yaw_deg_per_m=60.0)
    tr = plan_camera_trajectory(way, cfg, np.random.default_rng(1))
    T = tr.cam2world
    assert np.allclose(np.einsum("nji,njk->nik", T[:, :3, :3], T[:, :3, :3]), np.eye(3), atol=1e-9)
    # positions stay on the planned path (xz) and at camera height above its floor
    assert np.allclose(T[:, [0, 2], 3], tr.floor_points[:, [0, 2]])
    h = T[:, 1, 3] - tr.floor_points[:, 1]
    assert abs(h.mean() - cfg.camera_height_m) < 0.02 and 0.02 < h.std() < 0.08 and np.abs(h - 1.4).max() < 0.25
    # yaw rate per metre of path is bounded
    yaw = _yaw(T)
    rate = np.degrees(np.abs(np.diff(yaw))) / cfg.step_m
    assert rate.max() <= cfg.max_yaw_deg_per_m + 1e-6
    # on the middle of the long straight legs the camera looks along the path
    s = tr.arclength
    first_leg = (s > 1.0) & (s < 3.0)
    assert np.degrees(np.abs(yaw[first_leg])).max() < 5.0
    second_leg = (s > 7.0) & (s < 8.5)
    assert np.degrees(np.abs(yaw[second_leg] - np.pi / 2)).max() < 5.0


def test_trajectory_follows_stairs():
    # 3 m flat, a 4 m long stair ramp rising 2.7 m, 3 m flat on the upper floor
    way = np.array([[0, 0, 0], [0, 0, 3], [0, 2.7, 7], [0, 2.7, 10]], float)
    tr = plan_camera_trajectory(way, _cfg(height_jitter_m=0.0, pitch_jitter_deg=0.0), np.random.default_rng(0))
    y = tr.cam2world[:, 1, 3]
    assert np.isclose(y[0], 1.4, atol=1e-6) and np.isclose(y[-1], 4.1, atol=1e-6)
    mid = np.argmin(np.abs(tr.cam2world[:, 2, 3] - 5.0))
    assert abs(y[mid] - (1.35 + 1.4)) < 0.05  # halfway up the ramp
    assert np.all(np.diff(y) > -1e-9)  # never goes down while climbing
    pitch = np.degrees(np.arcsin(tr.cam2world[:, 1, 2]))
    assert pitch[mid] > 5.0  # looks up the stairs (base pitch is -5 deg)


def test_look_around_rotates_in_place():
    way = np.array([[0, 0, 0], [0, 0, 12]], float)
    cfg = _cfg(look_around_every_m=3.0, look_around_yaw_deg=60.0, look_around_step_deg=2.0, height_jitter_m=0.0)
    tr = plan_camera_trajectory(way, cfg, np.random.default_rng(3))
    assert tr.look_around.any()
    idx = np.flatnonzero(tr.look_around)
    # sweep poses stand where the path stopped, and turn up to 60 deg away from the path
    for i in idx:
        stop = np.flatnonzero(~tr.look_around[:i])[-1]
        assert np.allclose(tr.cam2world[i, :3, 3], tr.cam2world[stop, :3, 3])
        assert tr.arclength[i] == tr.arclength[stop]
    yaw = np.degrees(np.abs(_yaw(tr.cam2world)))
    assert 25.0 < yaw[idx].max() <= 60.0 + 1e-6
    assert np.degrees(np.abs(np.diff(_yaw(tr.cam2world)))).max() <= 2.0 + 1e-6


def test_select_keyframes_thresholds():
    rng = np.random.default_rng(0)
    way = np.array([[0, 0, 0], [0, 0, 4], [4, 0, 4], [4, 0, 0]], float)
    cfg = _cfg(look_around_every_m=2.0)
    T = plan_camera_trajectory(way, cfg, rng).cam2world
    tau, rot = 0.1, 10.0
    keys = select_keyframes(T, tau, rot)
    assert keys[0] == 0 and keys[-1] == len(T) - 1 and np.all(np.diff(keys) > 0)

    def moved(a, b):
        return np.linalg.norm(T[a, :3, 3] - T[b, :3, 3]), rotation_angle_deg(T[a, :3, :3].T @ T[b, :3, :3])

    for a, b in zip(keys[:-2], keys[1:-1]):
        d, r = moved(a, b)
        assert d >= tau or r >= rot  # each keyframe crossed a threshold...
        for i in range(a + 1, b):  # ...and is the first pose that did
            d, r = moved(a, i)
            assert d < tau and r < rot


def test_select_keyframes_exact_indices_at_the_threshold():
    """A pose exactly at a threshold is a keyframe (>=, not >), even when the distance or angle
    computes a hair below it in floating point."""
    tau, rot = 0.1, 10.0
    # straight walk, 1/3 of tau per pose: every third pose is tau from the previous keyframe
    walk = np.tile(np.eye(4), (31, 1, 1))
    walk[:, 2, 3] = np.arange(31) * (tau / 3)
    steps = np.linalg.norm(np.diff(walk[::3, :3, 3], axis=0), axis=1)
    assert (steps < tau).any()  # the float distances straddle tau: the test needs the tolerance
    assert select_keyframes(walk, tau, rot).tolist() == list(range(0, 31, 3))
    # a pure in-place rotation, 1 degree per pose: keyframes every 10 degrees
    spin = np.tile(np.eye(4), (91, 1, 1))
    spin[:, :3, :3] = look_rotation(np.radians(np.arange(91)), 0.0, 0.0)
    assert rotation_angle_deg(spin[0, :3, :3].T @ spin[10, :3, :3]) < rot  # 9.999999999999975
    assert select_keyframes(spin, tau, rot).tolist() == list(range(0, 91, 10))
    # either threshold alone makes a keyframe: walking 1/4 tau and turning 2.5 degrees per pose
    # reaches both at the fourth pose; walking 1/5 tau and turning 5 degrees, rotation first
    both = np.tile(np.eye(4), (13, 1, 1))
    both[:, :3, :3] = look_rotation(np.radians(2.5 * np.arange(13)), 0.0, 0.0)
    both[:, 2, 3] = np.arange(13) * (tau / 4)
    assert select_keyframes(both, tau, rot).tolist() == [0, 4, 8, 12]
    turn = both.copy()
    turn[:, :3, :3] = look_rotation(np.radians(5.0 * np.arange(13)), 0.0, 0.0)
    turn[:, 2, 3] = np.arange(13) * (tau / 5)
    assert select_keyframes(turn, tau, rot).tolist() == [0, 2, 4, 6, 8, 10, 12]
    # the last pose is always kept, a single pose is one keyframe
    assert select_keyframes(walk[:5], tau, rot).tolist() == [0, 3, 4]
    assert select_keyframes(walk[:1], tau, rot).tolist() == [0]


def test_look_around_turns_towards_open_space_only_as_far_as_it_stays_free():
    # walking along +z with a wall 0.6 m to the camera's left (x = +0.6: positive yaw turns
    # towards +x) and open space to its right; free view computed analytically
    def free_view(eye, yaw):
        s = np.sin(yaw)
        return (0.6 - eye[0]) / s if s > 1e-12 else np.inf

    way = np.array([[0, 0, 0], [0, 0, 30]], float)
    cfg = _cfg(look_around_every_m=2.0, look_around_yaw_deg=80.0, look_around_min_free_m=1.0, height_jitter_m=0.0,
               avoid_wall_view_m=0.0)  # the walking heading ignores the wall here (tested below)
    blind = plan_camera_trajectory(way, cfg, np.random.default_rng(2))
    aware = plan_camera_trajectory(way, cfg, np.random.default_rng(2), free_view=free_view)

    def sweep_views(tr):
        idx = np.flatnonzero(tr.look_around)
        return np.array([free_view(tr.cam2world[i, :3, 3], _yaw(tr.cam2world)[i]) for i in idx]), _yaw(tr.cam2world)[idx]

    views_blind, _ = sweep_views(blind)
    views, yaws = sweep_views(aware)
    assert (views_blind < 1.0).any()  # blind sweeps look at the wall from 0.6 m
    assert len(views) and views.min() >= 1.0 - 1e-9
    # towards the wall at most asin(0.6 / 1.0) = 36.9 degrees; the open side is used fully
    assert np.degrees(yaws.max()) <= 36.87 + 1e-6 and np.degrees(yaws.min()) < -36.87
    # the same random stream: the walking poses are the same with and without the scene
    assert np.allclose(blind.cam2world[~blind.look_around], aware.cam2world[~aware.look_around])
    # a corridor with no free side: no sweeps at all
    boxed = plan_camera_trajectory(way, cfg, np.random.default_rng(2), free_view=lambda eye, yaw: 0.5)
    assert not boxed.look_around.any() and np.allclose(boxed.cam2world, blind.cam2world[~blind.look_around])


def test_heading_turns_away_from_a_near_wall_view():
    # walking straight at a heading of 20 degrees; views turned more than 15 degrees towards +x
    # meet a wall 0.6 m away (a stylised door jamb), the others are free
    def free_view(eye, yaw):
        return 0.6 if yaw > np.radians(15.0) else np.inf

    yaw_path = np.radians(20.0)
    way = np.array([[0, 0, 0], [10 * np.sin(yaw_path), 0, 10 * np.cos(yaw_path)]])
    cfg = _cfg(avoid_wall_view_m=0.8, pitch_jitter_deg=0.0)
    blind = _yaw(plan_camera_trajectory(way, cfg, np.random.default_rng(0)).cam2world)
    aware = _yaw(plan_camera_trajectory(way, cfg, np.random.default_rng(0), free_view=free_view).cam2world)
    mid = slice(len(blind) // 4, 3 * len(blind) // 4)
    assert np.allclose(np.degrees(blind[mid]), 20.0, atol=0.5)
    # the smallest offset that frees the view: -10 degrees
    assert np.allclose(np.degrees(aware[mid]), 10.0, atol=0.5)
    assert all(free_view(None, y) >= 0.8 for y in aware[mid])
    # off: the scene is ignored
    off = _yaw(plan_camera_trajectory(way, _cfg(avoid_wall_view_m=0.0, pitch_jitter_deg=0.0), np.random.default_rng(0),
                                      free_view=free_view).cam2world)
    assert np.allclose(off, blind)
