"""Geometry core (numpy) and its torch twin, against independent computation."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from slamformer import geometry as tg
from slamformer.core import geometry as g


def random_poses(rng, n):
    R = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    t = rng.normal(size=(n, 3)) * 3
    return g.make_pose(R, t)


def test_se3_inverse_is_matrix_inverse():
    rng = np.random.default_rng(0)
    T = random_poses(rng, 10)
    assert np.allclose(g.se3_inverse(T), np.linalg.inv(T), atol=1e-12)
    assert np.allclose(g.se3_inverse(T) @ T, np.eye(4), atol=1e-12)


def test_compose_and_relative_pose():
    rng = np.random.default_rng(1)
    a, b = random_poses(rng, 2)
    rel = g.relative_pose(a, b)
    # b == a @ rel, and a point seen by b is the same world point via a
    assert np.allclose(g.se3_compose(a, rel), b, atol=1e-12)
    p_b = rng.normal(size=3)
    assert np.allclose(g.transform_points(b, p_b), g.transform_points(a, g.transform_points(rel, p_b)))


def test_opengl_opencv_round_trip_and_axes():
    rng = np.random.default_rng(2)
    T = random_poses(rng, 5)
    assert np.allclose(g.opencv_to_opengl(g.opengl_to_opencv(T)), T)
    # An OpenGL camera looks down its -z; the same camera in OpenCV looks down +z.
    T_gl = T[0]
    T_cv = g.opengl_to_opencv(T_gl)
    assert np.allclose(T_cv[:3, 2], -T_gl[:3, 2])
    assert np.allclose(T_cv[:3, 1], -T_gl[:3, 1])
    assert np.allclose(T_cv[:3, 0], T_gl[:3, 0])
    assert np.allclose(T_cv[:3, 3], T_gl[:3, 3])


def test_unproject_then_project_round_trip():
    rng = np.random.default_rng(3)
    H, W = 12, 17
    K = g.make_intrinsics(20.0, 23.0, 7.3, 5.1)
    depth = rng.uniform(0.5, 4.0, size=(H, W))
    T = random_poses(rng, 1)[0]
    world = g.depth_to_world_points(depth, K, T)
    uv, z = g.project_points(world, K, T)
    u, v = g.pixel_grid(H, W)
    assert np.allclose(uv[..., 0], u, atol=1e-9)
    assert np.allclose(uv[..., 1], v, atol=1e-9)
    assert np.allclose(z, depth, atol=1e-9)


def test_unproject_known_pixel():
    K = g.make_intrinsics(100.0, 50.0, 10.0, 5.0)
    depth = np.zeros((11, 21))
    depth[5, 20] = 2.0  # 10 px right of the principal point, on its row
    pts = g.unproject_depth(depth, K)
    assert np.allclose(pts[5, 20], [10 / 100 * 2.0, 0.0, 2.0])
    assert np.allclose(pts[0, 0], 0.0)  # invalid depth -> origin


def test_quaternions_both_orders_against_scipy():
    rot = Rotation.random(50, random_state=5)
    xyzw = rot.as_quat()  # scipy is scalar-last
    wxyz = xyzw[:, [3, 0, 1, 2]]
    R = rot.as_matrix()
    assert np.allclose(g.quat_xyzw_to_matrix(xyzw), R, atol=1e-12)
    assert np.allclose(g.quat_wxyz_to_matrix(wxyz), R, atol=1e-12)
    q = g.matrix_to_quat_wxyz(R)
    assert np.all(q[:, 0] >= 0)
    canon = np.where(wxyz[:, :1] < 0, -wxyz, wxyz)
    assert np.allclose(q, canon, atol=1e-10)
    assert np.allclose(g.matrix_to_quat_xyzw(R), canon[:, [1, 2, 3, 0]], atol=1e-10)
    # near-180 degree rotations (trace ~ -1) exercise the other branches
    for axis in np.eye(3):
        R180 = Rotation.from_rotvec(axis * (np.pi - 1e-9)).as_matrix()
        assert np.allclose(g.quat_wxyz_to_matrix(g.matrix_to_quat_wxyz(R180)), R180, atol=1e-8)


def test_umeyama_recovers_known_similarity():
    rng = np.random.default_rng(6)
    src = rng.normal(size=(100, 3))
    R = Rotation.from_euler("xyz", [30, -20, 75], degrees=True).as_matrix()
    s, t = 2.5, np.array([1.0, -2.0, 0.5])
    dst = s * src @ R.T + t
    s_est, R_est, t_est = g.umeyama_sim3(src, dst)
    assert s_est == pytest.approx(s, rel=1e-10)
    assert np.allclose(R_est, R, atol=1e-10)
    assert np.allclose(t_est, t, atol=1e-10)
    # Without scale: the best rigid fit of a scaled cloud keeps R, scale fixed at 1
    s1, R1, _ = g.umeyama_sim3(src, dst, with_scale=False)
    assert s1 == 1.0 and np.allclose(R1, R, atol=1e-10)


def test_umeyama_reflection_case_gives_rotation():
    rng = np.random.default_rng(7)
    src = rng.normal(size=(30, 3))
    dst = src * np.array([1, 1, -1])  # a mirror: no rotation fits exactly
    _, R, _ = g.umeyama_sim3(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_intrinsics_scaling_matches_cv2_resize():
    cv2 = pytest.importorskip("cv2")
    # A single bright pixel at (u, v) moves to the scaled principal-point convention.
    H, W = 40, 60
    K = g.make_intrinsics(50.0, 40.0, 29.5, 19.5)
    depth = np.full((H, W), 2.0)
    s = 0.5
    K2 = g.scale_intrinsics(K, s, s)
    # Image-centre ray: pixel-centre convention keeps the centre of the image at the centre.
    assert K2[0, 2] == pytest.approx((W * s - 1) / 2)
    assert K2[1, 2] == pytest.approx((H * s - 1) / 2)
    # Resizing a linear ramp image by area: values at new pixel centres equal the ramp at the
    # mapped positions, which is what the intrinsics claim.
    u, v = g.pixel_grid(H, W)
    ramp = u.astype(np.float32)
    small = cv2.resize(ramp, (int(W * s), int(H * s)), interpolation=cv2.INTER_LINEAR)
    u2, _ = g.pixel_grid(int(H * s), int(W * s))
    expected_u = (u2 + 0.5) / s - 0.5  # where the new pixel centre lies in the old image
    assert np.allclose(small, expected_u, atol=1e-4)
    # The ray through the new pixel centre equals the ray through the mapped old position
    x_new = (u2 - K2[0, 2]) / K2[0, 0]
    x_old = (expected_u - K[0, 2]) / K[0, 0]
    assert np.allclose(x_new, x_old)
    del depth


def test_crop_intrinsics_keeps_rays():
    K = g.make_intrinsics(50.0, 40.0, 30.2, 20.7)
    Kc = g.crop_intrinsics(K, 7, 3)
    # pixel (u, v) of the crop is (u + 7, v + 3) of the original: same ray
    for u, v in [(0, 0), (5, 9)]:
        r1 = np.linalg.inv(Kc) @ [u, v, 1]
        r0 = np.linalg.inv(K) @ [u + 7, v + 3, 1]
        assert np.allclose(r1, r0)


# ---------------------------------------------------------------- torch twin
def _t(x):
    return torch.as_tensor(x, dtype=torch.float64)


def test_torch_twin_matches_numpy():
    rng = np.random.default_rng(8)
    T = random_poses(rng, 4)
    assert np.allclose(tg.se3_inverse(_t(T)).numpy(), g.se3_inverse(T))
    assert np.allclose(tg.relative_pose(_t(T[0]), _t(T[1])).numpy(), g.relative_pose(T[0], T[1]))
    assert np.allclose(tg.opengl_to_opencv(_t(T)).numpy(), g.opengl_to_opencv(T))
    K = g.make_intrinsics(20.0, 23.0, 7.3, 5.1)
    depth = rng.uniform(0.5, 4.0, size=(2, 9, 11))
    Ks = np.stack([K, g.scale_intrinsics(K, 0.7, 0.9)])
    pts = tg.depth_to_world_points(_t(depth), _t(Ks), _t(T[:2])).numpy()
    for i in range(2):
        assert np.allclose(pts[i], g.depth_to_world_points(depth[i], Ks[i], T[i]))
    uv, z = tg.project_points(_t(pts[0].reshape(-1, 3)), _t(Ks[0]), _t(T[0]))
    uv_np, z_np = g.project_points(pts[0].reshape(-1, 3), Ks[0], T[0])
    assert np.allclose(uv.numpy(), uv_np) and np.allclose(z.numpy(), z_np)
    R = T[:, :3, :3]
    assert np.allclose(tg.matrix_to_quat_wxyz(_t(R)).numpy(), g.matrix_to_quat_wxyz(R), atol=1e-10)
    assert np.allclose(tg.quat_xyzw_to_matrix(_t(g.matrix_to_quat_xyzw(R))).numpy(), R, atol=1e-10)
    assert np.allclose(tg.rotation_angle_deg(_t(R)).numpy(), g.rotation_angle_deg(R))
    assert np.allclose(tg.scale_intrinsics(_t(K), 0.5, 0.25).numpy(), g.scale_intrinsics(K, 0.5, 0.25))
    assert np.allclose(tg.crop_intrinsics(_t(K), 3, 4).numpy(), g.crop_intrinsics(K, 3, 4))


def test_torch_umeyama_batched_matches_numpy():
    rng = np.random.default_rng(9)
    src = rng.normal(size=(3, 40, 3))
    dst = rng.normal(size=(3, 40, 3)) + 2 * src
    s, R, t = tg.umeyama_sim3(_t(src), _t(dst))
    for i in range(3):
        s_np, R_np, t_np = g.umeyama_sim3(src[i], dst[i])
        assert s[i].item() == pytest.approx(s_np)
        assert np.allclose(R[i].numpy(), R_np) and np.allclose(t[i].numpy(), t_np)


def test_torch_quat_near_180():
    R = torch.as_tensor(Rotation.from_rotvec([[np.pi - 1e-7, 0, 0], [0, 0, np.pi - 1e-7], [0, 0.3, 0]]).as_matrix())
    q = tg.matrix_to_quat_wxyz(R)
    assert torch.allclose(tg.quat_wxyz_to_matrix(q), R, atol=1e-6)
