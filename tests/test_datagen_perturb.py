"""datagen.perturb: perturbation sampling, conventions and the reject/redraw logic."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.config import PerturbConfig
from datagen.perturb import (apply_perturbation, perturb_and_render, perturbation_between,
                             sample_perturbation)
from datagen.trajectory import look_rotation


@pytest.mark.parametrize("distribution", ["gaussian", "uniform"])
def test_sample_statistics_match_config(distribution):
    cfg = PerturbConfig(distribution=distribution, rotation_deg=[4.0, 2.0, 1.0], translation_m=[0.05, 0.02, 0.03])
    rng = np.random.default_rng(0)
    draws = [sample_perturbation(rng, cfg) for _ in range(20000)]
    ang = np.array([d[0] for d in draws])
    tr = np.array([d[1] for d in draws])
    want_a, want_t = np.array(cfg.rotation_deg), np.array(cfg.translation_m)
    if distribution == "uniform":  # std of U(-m, m) is m / sqrt(3); never beyond m
        assert np.all(np.abs(ang) <= want_a) and np.all(np.abs(tr) <= want_t)
        want_a, want_t = want_a / np.sqrt(3), want_t / np.sqrt(3)
    assert np.allclose(ang.std(0), want_a, rtol=0.03) and np.allclose(tr.std(0), want_t, rtol=0.03)
    assert np.allclose(ang.mean(0), 0, atol=0.1) and np.allclose(tr.mean(0), 0, atol=0.002)


def test_angle_conventions():
    T = np.eye(4)
    T[:3, :3] = look_rotation(0.4, 0.0, 0.0)
    # positive yaw turns left (right-handed about the camera's up axis, i.e. towards camera -x),
    # like the trajectory's yaw about world up (for a level camera the two agree exactly)
    Ty = apply_perturbation(T, [5.0, 0, 0], [0, 0, 0])
    assert np.allclose(Ty[:3, :3], look_rotation(0.4 + np.radians(5.0), 0.0, 0.0), atol=1e-9)
    T[:3, :3] = look_rotation(0.4, -0.1, 0.0)
    Ty = apply_perturbation(T, [5.0, 0, 0], [0, 0, 0])
    assert Ty[:3, 2] @ T[:3, 0] < 0 and np.isclose(Ty[:3, 2] @ T[:3, 2], np.cos(np.radians(5.0)))
    # positive pitch looks up: the optical axis gains world-up component
    Tp = apply_perturbation(T, [0, 5.0, 0], [0, 0, 0])
    assert np.allclose(Tp[:3, :3], look_rotation(0.4, -0.1 + np.radians(5.0), 0.0), atol=1e-9)
    # roll keeps the optical axis
    Tr = apply_perturbation(T, [0, 0, 7.0], [0, 0, 0])
    assert np.allclose(Tr[:3, 2], T[:3, 2]) and not np.allclose(Tr[:3, 0], T[:3, 0])


def test_perturbation_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(50):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
        T[:3, 3] = rng.normal(size=3)
        a, t = rng.normal(scale=[5, 3, 2]), rng.normal(scale=0.05, size=3)
        P = apply_perturbation(T, a, t)
        a2, t2 = perturbation_between(T, P)
        assert np.allclose(a, a2, atol=1e-9) and np.allclose(t, t2, atol=1e-12)
        assert np.allclose(P[:3, :3].T @ P[:3, :3], np.eye(3), atol=1e-12)


def _render_stub(valid_fraction_of):
    """A render whose depth is valid on a pose-dependent share of pixels (logic test only)."""
    def render(T):
        depth = np.zeros((10, 10), np.float32)
        k = int(round(100 * valid_fraction_of(T)))
        depth.reshape(-1)[:k] = 2.0
        return np.zeros((10, 10, 3), np.uint8), depth
    return render


def test_rejection_enforces_clearance_and_valid_depth():
    cfg = PerturbConfig(rotation_deg=[3, 2, 1], translation_m=[0.1, 0.1, 0.1], min_clearance_m=0.1,
                        min_valid_depth_fraction=0.9, max_tries=50)
    planned = np.eye(4)
    # a wall at x = 0.05 + 0.1: poses with x > 0.05 are too close; renders looking right of a
    # yaw of 2 deg see a hole
    clearance = lambda p: 0.15 - p[0]
    render = _render_stub(lambda T: 1.0 if np.degrees(np.arctan2(T[0, 2], T[2, 2])) < 2.0 else 0.5)
    rng = np.random.default_rng(0)
    tries = []
    for _ in range(200):
        pk = perturb_and_render(planned, rng, cfg, clearance, render)
        assert pk is not None and not pk.fallback
        assert clearance(pk.cam2world[:3, 3]) >= cfg.min_clearance_m
        assert (pk.depth_m > 0).mean() >= 0.9
        a, t = perturbation_between(planned, pk.cam2world)
        assert np.allclose(a, pk.angles_deg) and np.allclose(t, pk.translation_m)
        tries.append(pk.tries)
    assert max(tries) > 1  # rejections happened and were redrawn


def test_fallback_and_drop():
    cfg = PerturbConfig(max_tries=5)
    planned = np.eye(4)
    ok_render = _render_stub(lambda T: 1.0)
    # every perturbed pose is rejected, the planned one passes: fallback
    only_planned = lambda p: 1.0 if np.allclose(p, 0) else 0.0
    pk = perturb_and_render(planned, np.random.default_rng(0), cfg, only_planned, ok_render)
    assert pk.fallback and np.array_equal(pk.cam2world, planned) and pk.tries == 6
    assert pk.rejections["clearance"] == 5
    # nothing passes: dropped
    assert perturb_and_render(planned, np.random.default_rng(0), cfg, lambda p: 0.0, ok_render) is None
    # perturbation disabled: the planned pose, one render
    pk = perturb_and_render(planned, np.random.default_rng(0), PerturbConfig(enabled=False), lambda p: 1.0, ok_render)
    assert not pk.fallback and np.array_equal(pk.cam2world, planned) and np.all(pk.angles_deg == 0)
