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
        return _TEXTURE, depth
    return render


_TEXTURE = np.random.default_rng(0).integers(0, 256, (10, 10, 3), dtype=np.uint8)  # not blank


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


# ---------------------------------------------------------------- the smooth process
def _acf(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Empirical autocorrelation (biased estimator) by FFT, lags 0..max_lag."""
    x = x - x.mean()
    f = np.fft.rfft(x, 2 * len(x))
    r = np.fft.irfft(f * np.conj(f))[:max_lag + 1]
    return r / r[0]


def _one_over_e_lag(x: np.ndarray, max_lag: int) -> float:
    r = _acf(x, max_lag)
    i = int(np.argmax(r < np.exp(-1)))
    # linear interpolation between the lags either side of 1/e
    return i - 1 + (r[i - 1] - np.exp(-1)) / (r[i - 1] - r[i])


def test_perturbation_track_has_the_configured_std_and_correlation_length():
    from datagen.perturb import perturbation_track

    step = 0.02
    cfg = PerturbConfig(rotation_deg=[3.0, 2.0, 1.0], translation_m=[0.03, 0.02, 0.01], correlation_length_m=0.75,
                        jitter_fraction=0.0)
    ang, tr = perturbation_track(60000, step, cfg, np.random.default_rng(0))
    track = np.hstack([ang, tr])
    assert np.allclose(track.std(0), [3.0, 2.0, 1.0, 0.03, 0.02, 0.01], rtol=1e-6)
    for c in range(6):  # 1/e autocorrelation at 0.75 m of path = 37.5 dense steps
        assert abs(_one_over_e_lag(track[:, c], 200) * step - 0.75) < 0.08, c
    # channels are independent of each other
    corr = np.corrcoef(track.T)
    assert np.abs(corr - np.eye(6)).max() < 0.1
    # the fast part alone: 1/e at jitter_length_m
    cfg_fast = PerturbConfig(jitter_fraction=1.0, jitter_length_m=0.1)
    ang, _ = perturbation_track(60000, step, cfg_fast, np.random.default_rng(1))
    assert abs(_one_over_e_lag(ang[:, 0], 50) * step - 0.1) < 0.015
    # the mix: std still the magnitude; the fast share j^2 of the variance decorrelates within
    # a few steps (autocorrelation at 0.2 m: ~ (1 - j^2) of the slow part's)
    cfg_mix = PerturbConfig(rotation_deg=[3.0, 2.0, 1.0], jitter_fraction=0.3, correlation_length_m=0.75,
                            jitter_length_m=0.1)
    ang, _ = perturbation_track(60000, step, cfg_mix, np.random.default_rng(2))
    assert np.isclose(ang[:, 0].std(), 3.0, rtol=0.02)
    r = _acf(ang[:, 0], 10)
    slow_at_10 = np.exp(-(10 * step / 0.75) ** 2)
    assert abs(r[10] - (1 - 0.3 ** 2) * slow_at_10) < 0.03


def _walk():
    from datagen.config import TrajectoryConfig
    from datagen.trajectory import plan_camera_trajectory

    way = np.array([[0, 0, 0], [0, 0, 6], [5, 0, 6], [5, 0, 12]], float)
    cfg = TrajectoryConfig(look_around_every_m=0.0)
    return plan_camera_trajectory(way, cfg, np.random.default_rng(4)), cfg


def _relative(T):
    R = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
    rot = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return rot, T[1:, :3, 3] - T[:-1, :3, 3]


def test_keyframes_on_smoothly_perturbed_poses_step_forward_about_tau():
    from datagen.perturb import smooth_perturbation
    from datagen.trajectory import select_keyframes

    traj, tcfg = _walk()
    tau = tcfg.keyframe_translation_m
    pcfg = PerturbConfig()  # the defaults: mode smooth
    smooth = smooth_perturbation(traj.cam2world, tcfg.step_m, pcfg, np.random.default_rng(5))
    # every dense pose carries its perturbation, recomputable from the two poses
    for i in (0, 100, 400):
        a, t = perturbation_between(traj.cam2world[i], smooth.cam2world[i])
        assert np.allclose(a, smooth.angles_deg[i]) and np.allclose(t, smooth.translation_m[i])
    keys = select_keyframes(smooth.cam2world, tau, tcfg.keyframe_rotation_deg)
    T = smooth.cam2world[keys]
    rot, step = _relative(T)
    length = np.linalg.norm(step, axis=1)[:-1]  # the last keyframe is the path's end
    assert length.min() >= tau - 1e-9 and length.max() < tau + 2 * tcfg.step_m
    planned_step = traj.cam2world[keys][1:, :3, 3] - traj.cam2world[keys][:-1, :3, 3]
    assert ((step * planned_step).sum(1) > 0).all()  # never backwards
    assert np.median(rot) < 1.5 and np.percentile(rot, 95) < 6.0
    # the independent draw (the old mode) at the same keyframes: noise, several degrees
    rng = np.random.default_rng(6)
    indep = np.array([apply_perturbation(traj.cam2world[k], *sample_perturbation(rng, pcfg)) for k in keys])
    rot_i, _ = _relative(indep)
    assert np.median(rot_i) > 3.0
    assert smooth_perturbation(traj.cam2world, tcfg.step_m, PerturbConfig(mode="independent"), rng) is None


def test_frame_rejection_reasons():
    from datagen.perturb import frame_rejection

    cfg = PerturbConfig(max_near_share=0.25)  # median >= 0.5 m, <= 25 % of pixels under 0.5 m, grey std >= 10
    tex = np.random.default_rng(0).integers(0, 256, (20, 20, 3), dtype=np.uint8)
    far = np.full((20, 20), 3.0, np.float32)
    assert frame_rejection(tex, far, cfg) is None
    close = np.full((20, 20), 0.4, np.float32)
    assert frame_rejection(tex, close, cfg) == "median_depth"
    near = far.copy()
    near[:6] = 0.3  # 30 % of the pixels
    assert frame_rejection(tex, near, cfg) == "near_pixels"
    assert frame_rejection(tex, near, PerturbConfig()) is None  # the default allows up to half
    near[:5] = 3.0
    near[5] = 0.3  # 5 %
    assert frame_rejection(tex, near, cfg) is None
    assert frame_rejection(np.full((20, 20, 3), 128, np.uint8), far, cfg) == "blank"
    holes = far.copy()
    holes[:3] = 0.0  # 15 % invalid (nothing hit): rejected only below min_valid_depth_fraction
    assert frame_rejection(tex, holes, cfg) == "valid_depth"
    assert frame_rejection(tex, holes, PerturbConfig(min_valid_depth_fraction=0.8)) is None
    off = PerturbConfig(min_median_depth_m=0.0, max_near_share=1.0, min_grey_std=0.0)
    assert frame_rejection(np.zeros((20, 20, 3), np.uint8), close, off) is None


def test_smooth_keyframe_is_retried_halved_then_planned_and_drops_are_counted():
    cfg = PerturbConfig()
    planned = np.eye(4)
    smooth = (np.array([2.0, 1.0, 0.5]), np.array([0.04, 0.0, 0.0]))
    render = _render_stub(lambda T: 1.0)
    # the full perturbation is too close to a wall at x = 0.13, the halved one is not
    rej, dropped = {}, {}
    pk = perturb_and_render(planned, None, cfg, lambda p: 0.13 - p[0], render, smooth=smooth,
                            rejections=rej, dropped=dropped)
    assert pk.tries == 2 and not pk.fallback and rej == {"clearance": 1} and dropped == {}
    assert np.allclose(pk.angles_deg, smooth[0] / 2) and np.allclose(pk.translation_m, smooth[1] / 2)
    # only the planned pose passes: fallback after two rejections
    pk = perturb_and_render(planned, None, cfg, lambda p: 1.0 if np.allclose(p, 0) else 0.0, render,
                            smooth=smooth, rejections=rej, dropped=dropped)
    assert pk.fallback and pk.tries == 3 and rej == {"clearance": 3}
    # nothing passes: dropped, with the planned pose's reason
    blank = lambda T: (np.zeros((10, 10, 3), np.uint8), np.full((10, 10), 2.0, np.float32))  # noqa: E731
    assert perturb_and_render(planned, None, cfg, lambda p: 1.0, blank, smooth=smooth, rejections=rej,
                              dropped=dropped) is None
    assert rej == {"clearance": 3, "blank": 3} and dropped == {"blank": 1}
