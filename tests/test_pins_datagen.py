"""Data-side properties pinned with hand-built inputs (issue 26, item 1: "data-side properties").

- Manifest `format_version` bounds: 1 (old) is read and upgraded, 2 read as it is; 0, negative,
  newer, and values that are not a version number are refused, naming the value.
- Start/goal sampling on a scripted corridor simulator (regions 2 m long, two islands with no
  path between them): a pair with no path is never returned, and the "longest reachable pair"
  of the failure message is the longest *finite* distance queried; the goal is always in a
  different region than the start (by the simulator's own region lookup) when asked, while the
  same corridor gives same-region pairs when not.
- Route chaining (`extend_route`) on the same corridor, where each leg can only reach the next
  region: the route stops at exactly `min_regions` regions, counts the pair's own regions,
  and adds at most `max_extra_goals` legs.
- Rotation handling on poses that are not pure yaw (roll and pitch too): the keyframe rule's
  turn angle, the quality report's pair rotation, the perturbation's composition order (and the
  vectorised smooth path against the per-pose one), and the validator's rigidity check.
"""
from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.config import PerturbConfig, StartGoalConfig


# ---------------------------------------------------------------- manifest versions
def _v1():
    return {"format_version": 1, "generator": "training.data.convert (tum) v3",
            "sequences": [{"id": "a", "shard": "train-000000.tar", "num_frames": 4}],
            "skipped": [{"scene_id": "s", "sequences": ["s_000", "s_001"], "reason": "no path"}]}


def test_manifest_version_1_is_upgraded_and_2_read_as_written(tmp_path):
    from datagen.manifest import FORMAT_VERSION, ManifestError, Manifest, read

    assert FORMAT_VERSION == 2
    (tmp_path / "manifest.json").write_text(json.dumps(_v1()))
    m = read(tmp_path)
    assert m.format_version == 2
    assert m.generator == {"name": "training.data.convert", "dataset": "tum", "version": "3"}
    assert [(s.scene_id, s.sequence_id) for s in m.skipped] == [("s", "s_000"), ("s", "s_001")]
    v2 = Manifest.from_dict({"format_version": 2, "generator": {"name": "datagen"}, "sequences": []})
    assert v2.format_version == 2 and v2.generator == {"name": "datagen"}
    # version 1's dialect is only upgraded in version 1: the same fields in a version-2
    # manifest are errors, not silently rewritten
    with pytest.raises(ManifestError, match="'generator' is not an object"):
        Manifest.from_dict({**_v1(), "format_version": 2, "skipped": []})


@pytest.mark.parametrize("version", [0, -1, -2, 3, 99, None, "2", "1", 1.5, True, [2]])
def test_manifest_versions_outside_the_readable_ones_are_refused(tmp_path, version):
    from datagen.manifest import ManifestError, Manifest, read

    d = {**_v1(), "format_version": version}
    with pytest.raises(ManifestError, match=rf"format_version {re.escape(repr(version))}, this reader knows \[1, 2\]"):
        Manifest.from_dict(d)
    (tmp_path / "manifest.json").write_text(json.dumps(d))
    with pytest.raises(ManifestError, match="manifest.json: format_version"):
        read(tmp_path)


# ---------------------------------------------------------------- a scripted corridor
class Corridor:
    """Points on the x axis (y is up). Region k covers x in [2k, 2k + 2) for 0 <= x < 20, -1
    outside. With `split`, x < 10 and x >= 10 are two islands: no path between them (geodesic
    inf, empty shortest path). Paths are straight lines."""

    def __init__(self, split: bool):
        self.split = split
        self.queries: list[float] = []

    def region_of(self, p):
        x = float(p[0])
        return int(x // 2) if 0 <= x < 20 else -1

    def _island(self, p):
        return int(self.split and p[0] >= 10)

    def geodesic_distance(self, a, b):
        d = float(np.linalg.norm(np.subtract(a, b))) if self._island(a) == self._island(b) else float("inf")
        self.queries.append(d)
        return d

    def shortest_path(self, a, b):
        if self._island(a) != self._island(b):
            return np.zeros((0, 3))
        return np.array([a, b], float)


def _points(xs):
    xs = np.asarray(xs, float)
    return np.c_[xs, np.zeros(len(xs)), np.zeros(len(xs))]


def _cands(sim, xs):
    pts = _points(xs)
    return pts, np.array([sim.region_of(p) for p in pts])


def test_start_goal_never_returns_a_pair_without_a_path():
    """Candidates at x = 0.5, 3.5, 9.5 (regions 0, 1, 4: the first island) and 10.5, 13.5, 19.5
    (regions 5, 6, 9: the second), and one outside every region (-0.5). Within an island the
    distances are 3, 6 and 9 m; across, up to 19 m but no path. With min_geodesic 8.5 m the
    only pairs are 0.5 <-> 9.5 and 10.5 <-> 19.5; with 9.5 m there is none: NoValidPair, and
    the longest reachable pair it names is the longest finite distance among the queries made."""
    from datagen.startgoal import NoValidPair, sample_start_goal

    sim = Corridor(split=True)
    cands = _cands(sim, [-0.5, 0.5, 3.5, 9.5, 10.5, 13.5, 19.5])
    allowed = {(0.5, 9.5), (9.5, 0.5), (10.5, 19.5), (19.5, 10.5)}
    for seed in range(12):
        sg = sample_start_goal(sim, np.random.default_rng(seed),
                               StartGoalConfig(min_geodesic_m=8.5, max_tries=200), np.array([0.0]), cands)
        assert (sg.start[0], sg.goal[0]) in allowed and sg.geodesic_m == pytest.approx(9.0)
    sim.queries.clear()
    with pytest.raises(NoValidPair) as info:
        sample_start_goal(sim, np.random.default_rng(0), StartGoalConfig(min_geodesic_m=9.5, max_tries=60),
                          np.array([0.0]), cands)
    assert np.isinf(sim.queries).any()  # pairs across the islands were tried
    best = max(d for d in sim.queries if np.isfinite(d))
    assert f"longest reachable pair found: {best:.1f} m" in str(info.value) and best <= 9.0
    assert len(sim.queries) <= 60


def test_start_goal_goal_is_in_another_region_than_the_start():
    """One island, two candidates per 2 m region, min_geodesic 0.5 m: half of every start's
    neighbours within a region would qualify but for the rule. Over 40 seeds every pair's
    regions differ, and each equals the simulator's lookup of its point; without the rule some
    pairs share a region (so the rule is what separates them). Points outside every region
    (-1) are never used when the rule is on."""
    from datagen.startgoal import sample_start_goal

    sim = Corridor(split=False)
    cands = _cands(sim, np.r_[-1.5, -0.5, np.arange(0.5, 8.0, 1.0), 21.0])
    same = 0
    for seed in range(40):
        sg = sample_start_goal(sim, np.random.default_rng(seed), StartGoalConfig(min_geodesic_m=0.5, max_tries=50),
                               np.array([0.0]), cands)
        assert sg.start_region == sim.region_of(sg.start) >= 0 and sg.goal_region == sim.region_of(sg.goal) >= 0
        assert sg.start_region != sg.goal_region
        off = sample_start_goal(sim, np.random.default_rng(seed),
                                StartGoalConfig(min_geodesic_m=0.5, max_tries=50, require_different_regions=False),
                                np.array([0.0]), cands)
        same += off.start_region == off.goal_region
    assert same > 0


# ---------------------------------------------------------------- route: the min_regions stop
def _route_cfg(**kw):
    return StartGoalConfig(**{"leg_min_geodesic_m": 0.5, "leg_max_geodesic_m": 2.5, "max_extra_goals": 20, **kw})


def _regions_dense(sim, path, step=0.01):
    out = []
    for a, b in zip(path[:-1], path[1:]):
        for s in np.arange(0.0, 1.0, step / max(np.linalg.norm(b - a), 1e-9)):
            r = sim.region_of(a + s * (b - a))
            if r >= 0 and r not in out:
                out.append(r)
    r = sim.region_of(path[-1])
    return out + ([r] if r >= 0 and r not in out else [])


@pytest.mark.parametrize("min_regions", [1, 2, 3, 5])
def test_route_stops_at_exactly_min_regions(min_regions):
    """Candidates at the region centres x = 1, 3, ..., 19; the pair walks 0.2 -> 1.8 (region
    0 only); a leg may be at most 2.5 m, so each leg reaches just the next region: the route
    must end with regions 0 .. min_regions - 1, its goals at 1.8, 3, 5, ..., and no more."""
    from datagen.route import extend_route

    sim = Corridor(split=False)
    cands = _cands(sim, np.arange(1.0, 20.0, 2.0))
    pair = _points([0.2, 1.8])
    route = extend_route(sim, np.random.default_rng(0), pair, pair[-1], cands, _route_cfg(min_regions=min_regions))
    assert route.regions == list(range(min_regions))
    assert [g[0] for g in route.goals] == [1.8] + [2.0 * k + 1 for k in range(1, min_regions)]
    assert np.array_equal(route.path[:2], pair) and route.path[-1][0] == route.goals[-1][0]
    assert _regions_dense(sim, route.path) == route.regions  # counted independently along the path


def test_route_counts_the_pairs_own_regions_and_caps_the_legs():
    """A pair 0.2 -> 3.8 already crosses regions 0 and 1: min_regions 2 adds nothing, 3 adds
    one leg. With min_regions 9 but max_extra_goals 3, exactly three legs are added (regions
    0 .. 3 from a pair in region 0)."""
    from datagen.route import extend_route

    sim = Corridor(split=False)
    cands = _cands(sim, np.arange(1.0, 20.0, 2.0))
    pair = _points([0.2, 3.8])
    r2 = extend_route(sim, np.random.default_rng(0), pair, pair[-1], cands, _route_cfg(min_regions=2))
    assert r2.regions == [0, 1] and len(r2.goals) == 1 and np.array_equal(r2.path, pair)
    r3 = extend_route(sim, np.random.default_rng(0), pair, pair[-1], cands, _route_cfg(min_regions=3))
    assert r3.regions == [0, 1, 2] and [g[0] for g in r3.goals] == [3.8, 5.0]
    short = _points([0.2, 1.8])
    capped = extend_route(sim, np.random.default_rng(0), short, short[-1], cands,
                          _route_cfg(min_regions=9, max_extra_goals=3))
    assert capped.regions == [0, 1, 2, 3] and len(capped.goals) == 4


@pytest.mark.parametrize("leg_min", [0.5, 0.0])
def test_route_does_not_chain_across_islands(leg_min):
    """Past the island border (x = 10) there is no path: the route ends at region 4 although
    min_regions asks for 8 and legs remain; also with no lower bound on a leg's length (an
    empty path's length, 0, is then within bounds)."""
    from datagen.route import extend_route

    sim = Corridor(split=True)
    cands = _cands(sim, np.arange(1.0, 20.0, 2.0))
    pair = _points([0.2, 1.8])
    route = extend_route(sim, np.random.default_rng(0), pair, pair[-1], cands,
                         _route_cfg(min_regions=8, leg_min_geodesic_m=leg_min))
    assert route.regions == [0, 1, 2, 3, 4] and route.path[:, 0].max() < 10


# ---------------------------------------------------------------- rotations beyond yaw
def _rot(rng, n, deg):
    """n random rotations of up to `deg` degrees about random axes (roll and pitch included)."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return Rotation.from_rotvec(axes * np.radians(rng.uniform(0, deg, (n, 1))))


def _scipy_angle(Ra, Rb):
    return np.degrees((Rotation.from_matrix(Ra).inv() * Rotation.from_matrix(Rb)).magnitude())


def test_keyframe_turn_counts_roll_and_pitch():
    """A camera that only rolls (about its optical axis), 1 degree per pose at a fixed spot,
    makes a keyframe every 10 degrees exactly as a turning one does; so does one that only
    pitches; and a random tumbling walk gives the indices of a brute-force scipy loop."""
    from datagen.trajectory import look_rotation, select_keyframes

    for yaw, pitch, roll in ((0.3, 0.0, np.radians(np.arange(41))), (0.3, np.radians(np.arange(41) - 20.0), 0.0)):
        T = np.tile(np.eye(4), (41, 1, 1))
        T[:, :3, :3] = look_rotation(yaw, pitch, roll)
        assert select_keyframes(T, 0.1, 10.0).tolist() == [0, 10, 20, 30, 40]
    rng = np.random.default_rng(3)
    n = 60
    R = np.empty((n, 3, 3))
    R[0] = Rotation.random(random_state=4).as_matrix()
    steps = _rot(rng, n, 4.0).as_matrix()
    for i in range(1, n):
        R[i] = R[i - 1] @ steps[i]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = np.cumsum(rng.uniform(0, 0.02, (n, 3)), 0)
    keys = [0]
    for i in range(1, n):
        if (np.linalg.norm(T[i, :3, 3] - T[keys[-1], :3, 3]) >= 0.1
                or _scipy_angle(R[keys[-1]], R[i]) >= 10.0):
            keys.append(i)
    keys += [] if keys[-1] == n - 1 else [n - 1]
    assert select_keyframes(T, 0.1, 10.0).tolist() == keys and len(keys) > 4


def test_quality_pair_rotation_of_tumbling_poses():
    """pair_motion's rotation between consecutive poses equals scipy's angle of the relative
    rotation for arbitrary rotations, and a pure roll of 7 degrees reads 7 (not 0)."""
    from datagen.quality import pair_motion
    from datagen.trajectory import look_rotation

    rng = np.random.default_rng(1)
    n = 12
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=2).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3))
    rot, step, _ = pair_motion(T, T)
    want = [_scipy_angle(T[i, :3, :3], T[i + 1, :3, :3]) for i in range(n - 1)]
    np.testing.assert_allclose(rot, want, atol=1e-6)
    np.testing.assert_allclose(step, np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1))
    R = np.tile(np.eye(4), (2, 1, 1))
    R[:, :3, :3] = look_rotation(0.4, -0.2, np.radians([3.0, 10.0]))
    assert pair_motion(R, R)[0][0] == pytest.approx(7.0, abs=1e-9)


def test_perturbation_composes_yaw_then_pitch_then_roll_in_the_camera_frame():
    """R' = R @ Ry(-yaw) @ Rx(pitch) @ Rz(roll) (intrinsic: yaw about the camera's up, then
    pitch, then roll), with the three written out by hand; the angles read back from any pose;
    and the vectorised smooth path perturbs each pose exactly as apply_perturbation does."""
    from datagen.perturb import apply_perturbation, perturbation_between, smooth_perturbation

    def Rx(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

    def Ry(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    def Rz(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [25, -40, 70], degrees=True).as_matrix()
    T[:3, 3] = [1.0, 2.0, 3.0]
    yaw, pitch, roll = 12.0, -8.0, 5.0
    P = apply_perturbation(T, [yaw, pitch, roll], [0.1, 0.0, -0.2])
    want = T[:3, :3] @ Ry(np.radians(-yaw)) @ Rx(np.radians(pitch)) @ Rz(np.radians(roll))
    np.testing.assert_allclose(P[:3, :3], want, atol=1e-12)
    np.testing.assert_allclose(P[:3, 3], [1.1, 2.0, 2.8], atol=1e-12)
    a, t = perturbation_between(T, P)
    np.testing.assert_allclose(a, [yaw, pitch, roll], atol=1e-9)
    rng = np.random.default_rng(0)
    planned = np.tile(np.eye(4), (30, 1, 1))
    planned[:, :3, :3] = Rotation.random(30, random_state=5).as_matrix()
    planned[:, :3, 3] = rng.normal(size=(30, 3))
    sm = smooth_perturbation(planned, 0.05, PerturbConfig(rotation_deg=[6.0, 4.0, 3.0]), rng)
    for i in range(30):
        np.testing.assert_allclose(sm.cam2world[i], apply_perturbation(planned[i], *sm.at(i)), atol=1e-12)


def test_validator_rigidity_check_on_general_rotations():
    """Random full rotations (roll, pitch, yaw) are rigid; a mirrored one (det -1), a scaled
    one and a sheared one are not, each named for what is wrong."""
    from datagen.validate import _rigid_problem

    for k in range(20):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=k).as_matrix()
        T[:3, 3] = [k, -k, 0.5]
        assert _rigid_problem(T, "cam2world") is None
        mirrored = T.copy()
        mirrored[:3, 0] *= -1
        assert "determinant -1.000000" in _rigid_problem(mirrored, "cam2world")
        scaled = T.copy()
        scaled[:3, :3] *= 1.001
        assert "not orthonormal" in _rigid_problem(scaled, "cam2world")
        sheared = T.copy()
        sheared[:3, 1] += 0.01 * sheared[:3, 0]
        assert "not orthonormal" in _rigid_problem(sheared, "cam2world")
        bottom = T.copy()
        bottom[3, 0] = 0.1
        assert "last row" in _rigid_problem(bottom, "cam2world")


@pytest.mark.parametrize("bad,what", [
    (np.diag([1.0, 1.0, -1.0]), "mirrored"),
    (np.diag([1.0, 1.0, 1.1]), "scaled"),
    (np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "sheared"),
])
def test_the_readers_camera_check_refuses_a_rotation_that_is_not_one(bad, what):
    from datagen.shards import ShardFormatError, check_camera

    K = [[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()  # roll, pitch and yaw
    T[:3, 3] = [1.0, 2.0, 3.0]
    K_out, T_out = check_camera({"K": K, "cam2world": T.tolist()})
    assert np.array_equal(T_out, T)
    noisy = T.copy()
    noisy[:3, :3] += 2e-4  # float32-text noise, as converted datasets hold: accepted
    check_camera({"K": K, "cam2world": noisy.tolist()})
    T_bad = T.copy()
    T_bad[:3, :3] = T[:3, :3] @ bad
    with pytest.raises(ShardFormatError, match="not orthonormal|determinant -1.0000, not [+]1"):
        check_camera({"K": K, "cam2world": T_bad.tolist()})
