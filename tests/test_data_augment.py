"""Resolution buckets, crop/resize with exact intrinsics, colour jitter, points from depth.

The geometric tests check the augmented pixels against the ORIGINAL camera: a resampled depth
pixel, unprojected with the new intrinsics and the pose, must land on the world point of the
original pixel it was taken from (to within that pixel's footprint), and a resampled colour must
be the original image's colour where the new pixel's ray meets it."""
import cv2
import numpy as np
import pytest

from data_fixtures import PLANE_D, PLANE_N, make_K, make_frames, plane_depth, random_pose, unique_depth, unique_depth_pixel
from datagen.shards import DecodedFrame
from slamformer.core.geometry import depth_to_world_points, project_points, se3_inverse, transform_points, unproject_depth
from training.data.augment import (JitterParams, apply_jitter, augment_views, choose_resolution, crop_resize, draw_jitter,
                                   points_from_depth, principal_point_crop)
from training.data.config import RESOLUTIONS_518, WEIGHTS_518, JitterConfig

SIZES = [(64, 48), (64, 28), (40, 40), (224, 168), (518, 154)]


@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("zoom", [0, 7, 16])
def test_resampled_depth_unprojects_onto_its_source_pixels_world_point(size, zoom):
    H0, W0 = 90, 120
    K = make_K(W0, H0)
    T = random_pose(np.random.default_rng(zoom))
    depth = unique_depth(H0, W0)
    rgb = np.zeros((H0, W0, 3), np.uint8)
    rgb2, d2, K2 = crop_resize(rgb, depth, K, size, zoom)
    assert rgb2.shape == (size[1], size[0], 3) and d2.shape == (size[1], size[0])
    # Which original pixel each new depth came from (the value encodes it).
    us, vs = unique_depth_pixel(d2, H0, W0)
    world_new = depth_to_world_points(d2, K2, T)
    world_src = depth_to_world_points(depth, K, T)[vs, us]
    # The new pixel's ray must cross the original pixel that supplied its depth ...
    uv, z = project_points(world_new, K, T)
    assert np.abs(uv[..., 0] - us).max() <= 0.5 + 1e-6
    assert np.abs(uv[..., 1] - vs).max() <= 0.5 + 1e-6
    np.testing.assert_allclose(z, d2, rtol=1e-9, atol=1e-9)
    # ... so the world points agree to within half an original pixel at that depth.
    tol = d2[..., None] * 0.5 * np.sqrt(2) / K[0, 0] + 1e-9
    assert (np.linalg.norm(world_new - world_src, axis=-1, keepdims=True) <= tol).all()


def test_without_resize_world_points_are_identical():
    # Target == the principal-point crop: only crops happen, points must match exactly.
    H0, W0 = 48, 64
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 20.5], [0, 0, 1]])  # crop rows 0..41 (cy + 0.5 = 21)
    T = random_pose(np.random.default_rng(4))
    depth = plane_depth(K, T, H0, W0)
    x0, y0, x1, y1 = principal_point_crop(W0, H0, K)
    assert (x0, y0, x1, y1) == (0, 0, 64, 42)
    _, d2, K2 = crop_resize(np.zeros((H0, W0, 3), np.uint8), depth, K, (64, 40), 0)
    # 64x42 covers 64x40 at scale 1: only a centre crop of one row top and bottom.
    np.testing.assert_array_equal(d2, depth[1:41])
    np.testing.assert_allclose(depth_to_world_points(d2, K2, T), depth_to_world_points(depth, K, T)[1:41], atol=1e-12)


@pytest.mark.parametrize("size", [(64, 48), (40, 22), (200, 150), (130, 90)])  # area, area, bilinear up, bilinear down
def test_resampled_colour_matches_the_original_where_the_ray_lands(size):
    # A linear colour ramp: area averaging and bilinear interpolation both reproduce a linear
    # function at the footprint centre, so the colour tells where a new pixel samples from.
    H0, W0 = 120, 160
    K = make_K(W0, H0)
    v, u = np.mgrid[0:H0, 0:W0].astype(np.float64)
    # float32 so no uint8 rounding hides a sub-pixel error (the resampling is dtype-agnostic)
    rgb = np.stack([u, v * 2.0, np.full_like(u, 7.0)], -1).astype(np.float32)
    rgb2, _, K2 = crop_resize(rgb, np.ones((H0, W0), np.float32), K, size, 5)
    H, W = size[1], size[0]
    v2, u2 = np.mgrid[0:H, 0:W].astype(np.float64)
    pix = np.stack([u2, v2, np.ones_like(u2)], -1) @ (K @ np.linalg.inv(K2)).T  # new pixel -> original pixel
    inner = (slice(2, H - 2), slice(2, W - 2))  # resize borders replicate edge pixels
    np.testing.assert_allclose(rgb2[..., 0][inner], pix[..., 0][inner], atol=0.05)  # area resampling: ~0.03 px
    np.testing.assert_allclose(rgb2[..., 1][inner], 2.0 * pix[..., 1][inner], atol=0.1)


def test_principal_point_crop_centres_the_principal_point():
    for cx, cy in [(10.2, 30.0), (50.0, 5.7), (31.5, 23.5)]:
        K = np.array([[40.0, 0, cx], [0, 40.0, cy], [0, 0, 1]])
        x0, y0, x1, y1 = principal_point_crop(64, 48, K)
        assert abs((cx - x0) - (x1 - x0 - 1) / 2) <= 0.5 and abs((cy - y0) - (y1 - y0 - 1) / 2) <= 0.5
        assert 0 <= x0 < x1 <= 64 and 0 <= y0 < y1 <= 48
    with pytest.raises(ValueError, match="outside"):
        principal_point_crop(64, 48, np.array([[40.0, 0, 70.0], [0, 40.0, 20.0], [0, 0, 1]]))


def test_resolution_buckets_follow_weights():
    rng = np.random.default_rng(0)
    draws = [choose_resolution(RESOLUTIONS_518, WEIGHTS_518, rng) for _ in range(9000)]
    for res, w in zip(RESOLUTIONS_518, WEIGHTS_518):
        frac = np.mean([d == tuple(res) for d in draws])
        assert abs(frac - w / sum(WEIGHTS_518)) < 0.02
    with pytest.raises(ValueError):
        choose_resolution([[518, 392]], [1.0, 2.0], rng)


def test_jitter_factors_and_hue_shift():
    gray = np.full((4, 4, 3), 0.4, np.float32)
    out = apply_jitter(gray.copy(), JitterParams(1.5, 1.0, 1.0, 0.0, (0, 1, 2, 3)))
    np.testing.assert_allclose(out, 0.6, atol=1e-6)
    # Contrast scales the distance to the mean grey; saturation the distance to each pixel's grey.
    img = np.random.default_rng(0).uniform(0.2, 0.8, (8, 8, 3)).astype(np.float32)
    mean = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).mean()
    out = apply_jitter(img.copy(), JitterParams(1.0, 0.5, 1.0, 0.0, (1, 0, 2, 3)))
    np.testing.assert_allclose(out, (img - mean) * 0.5 + mean, atol=1e-5)
    red = np.zeros((2, 2, 3), np.float32)
    red[..., 0] = 0.8
    out = apply_jitter(red.copy(), JitterParams(1.0, 1.0, 1.0, 0.1, (3, 0, 1, 2)))
    hue = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)[..., 0]
    np.testing.assert_allclose(hue, 36.0, atol=0.5)  # 0.1 of the hue circle
    out = apply_jitter(red.copy(), JitterParams(1.0, 1.0, 1.0, -0.1, (3, 0, 1, 2)))
    np.testing.assert_allclose(cv2.cvtColor(out, cv2.COLOR_RGB2HSV)[..., 0], 324.0, atol=0.5)  # wraps below 0
    np.testing.assert_allclose(out.max(axis=-1), 0.8, atol=1e-5)  # hue keeps value and saturation
    assert draw_jitter(JitterConfig(prob=0.0), np.random.default_rng(0)) is None
    rng = np.random.default_rng(1)
    for _ in range(100):
        p = draw_jitter(JitterConfig(), rng)
        assert 0.5 <= p.brightness <= 1.5 and 0.5 <= p.contrast <= 1.5 and 0.5 <= p.saturation <= 1.5 and abs(p.hue) <= 0.1


def _decoded(frames):
    return [DecodedFrame("s", i, f.rgb, f.depth_m, f.K, f.cam2world, {}) for i, f in enumerate(frames)]


def test_augment_views_shares_one_jitter_and_keeps_geometry():
    rng = np.random.default_rng(0)
    frames = make_frames(3, rng, 60, 80)
    same = [frames[0]] * 3  # identical views must stay identical under the shared jitter
    out = augment_views(_decoded(same), (64, 42), 0, JitterConfig(), np.random.default_rng(5))
    assert out["images"].shape == (3, 3, 42, 64) and out["images"].dtype == np.float32
    assert np.array_equal(out["images"][0], out["images"][1]) and np.array_equal(out["images"][0], out["images"][2])
    plain = augment_views(_decoded(same), (64, 42), 0, JitterConfig(prob=0.0), np.random.default_rng(5))
    assert not np.allclose(out["images"][0], plain["images"][0], atol=1e-3)
    assert 0.0 <= out["images"].min() and out["images"].max() <= 1.0
    out = augment_views(_decoded(frames), (64, 42), 16, JitterConfig(), np.random.default_rng(6))
    for k, dt in [("depth", np.float32), ("valid", np.bool_), ("K", np.float32), ("cam2world", np.float32),
                  ("local_points", np.float32), ("world_points", np.float32)]:
        assert out[k].dtype == dt, k
    valid = out["valid"]
    assert np.array_equal(valid, out["depth"] > 0) and valid.mean() > 0.9
    # Every valid world point lies on the analytic plane the depth was rendered from.
    # Nearest-neighbour depth is off by at most half a source pixel along each axis: bound the
    # off-plane distance by that share of the steepest depth step between neighbouring pixels.
    d0 = np.stack([f.depth_m for f in frames]).astype(np.float64)
    step = max(np.abs(np.diff(d0[:, 1:], axis=2)).max(), np.abs(np.diff(d0[:, :, 2:], axis=1)).max())
    dist = out["world_points"][valid].astype(np.float64) @ PLANE_N - PLANE_D
    assert np.abs(dist).max() <= 1.5 * step  # 0.5 px per axis, times the ray length (< 1.5)
    assert np.median(np.abs(dist)) < 0.5 * step
    assert (out["world_points"][~valid] == 0).all() and (out["local_points"][~valid] == 0).all()


@pytest.mark.parametrize("skew", [0.0, 1.7])
def test_points_from_depth_equals_the_geometry_module(skew):
    rng = np.random.default_rng(3)
    K = make_K(40, 30)
    K[0, 1] = skew
    T = random_pose(rng)
    depth = rng.uniform(0.5, 20.0, (30, 40)).astype(np.float32)
    depth[5, :7] = 0.0
    local, world = points_from_depth(depth, K, T)
    ref_local = unproject_depth(depth, K)
    ref_world = transform_points(T, ref_local)
    ok = depth > 0
    np.testing.assert_allclose(local[ok], ref_local[ok], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(world[ok], ref_world[ok], rtol=1e-5, atol=1e-5)
    assert (local[~ok] == 0).all() and (world[~ok] == 0).all()


def test_points_from_depth_local_and_world_agree():
    rng = np.random.default_rng(2)
    K = make_K(32, 24)
    T = random_pose(rng)
    depth = plane_depth(K, T, 24, 32)
    depth[3, 4] = 0.0
    local, world = points_from_depth(depth, K, T)
    assert local.dtype == np.float32 and world.dtype == np.float32
    np.testing.assert_allclose(world[depth > 0] @ PLANE_N, PLANE_D, atol=1e-4)  # plane depth is exact
    np.testing.assert_allclose(transform_points(se3_inverse(T), world)[depth > 0], local[depth > 0], atol=1e-4)
    np.testing.assert_allclose(local[..., 2], depth, atol=1e-6)
    assert (world[3, 4] == 0).all()
