"""The habitat backend's camera mapping (centred square-pixel render + crop) and its import
behaviour, testable without habitat_sim: the crop must reproduce the requested K exactly."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from datagen.scenes.base import SceneDescription
from datagen.sim import SimulatorError, open_scene
from datagen.sim.camera import (cam2world_from_habitat, centered_crop_for, centered_intrinsics, check_pose,
                                habitat_agent_pose)
from slamformer.core.geometry import crop_intrinsics, make_intrinsics


@pytest.mark.parametrize("fx,cx,cy,w,h", [
    (200.0, 111.5, 111.5, 224, 224),  # centred: no enlargement
    (300.0, 250.0, 180.5, 518, 392),  # slightly off centre
    (150.0, 20.0, 300.0, 518, 392),  # far off centre, both directions
    (90.0, 0.0, 0.0, 64, 48),  # principal point at the top-left pixel centre
])
def test_centered_crop_reproduces_K(fx, cx, cy, w, h):
    K = make_intrinsics(fx, fx, cx, cy)
    crop = centered_crop_for(K, w, h)
    assert crop.x0 >= 0 and crop.y0 >= 0
    assert crop.x0 + w <= crop.render_width and crop.y0 + h <= crop.render_height
    K_big = centered_intrinsics(crop)
    # The centred render's principal point is its centre; cropping moves it onto (cx, cy).
    assert K_big[0, 2] == (crop.render_width - 1) / 2 and K_big[1, 2] == (crop.render_height - 1) / 2
    np.testing.assert_allclose(crop_intrinsics(K_big, crop.x0, crop.y0), K, rtol=1e-12, atol=1e-9)
    img = np.arange(crop.render_height * crop.render_width).reshape(crop.render_height, crop.render_width)
    assert crop.crop(img).shape == (h, w)
    assert crop.crop(img)[0, 0] == img[crop.y0, crop.x0]


def test_centered_crop_is_minimal_when_centred():
    crop = centered_crop_for(make_intrinsics(100.0, 100.0, 31.5, 23.5), 64, 48)
    assert (crop.render_width, crop.render_height, crop.x0, crop.y0) == (64, 48, 0, 0)
    assert crop.hfov_deg == pytest.approx(np.degrees(2 * np.arctan(32 / 100.0)))


@pytest.mark.parametrize("K,match", [
    (make_intrinsics(100.0, 110.0, 31.5, 23.5), "square pixels"),
    (make_intrinsics(100.0, 100.0, 31.3, 23.5), "half-pixel"),
    (np.array([[100.0, 2.0, 31.5], [0, 100.0, 23.5], [0, 0, 1]]), "skew"),
])
def test_centered_crop_refuses_what_it_cannot_honour(K, match):
    with pytest.raises(ValueError, match=match):
        centered_crop_for(K, 64, 48)


def _random_poses(n: int, seed: int) -> list[np.ndarray]:
    """Non-identity rigid OpenCV cam2world poses (scipy draws the rotations)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    poses = []
    for R in Rotation.random(n, random_state=seed).as_matrix():
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.uniform(-5, 5, 3)
        poses.append(T)
    return poses


@pytest.mark.parametrize("cam2world", _random_poses(8, seed=3))
def test_habitat_agent_pose_puts_the_opengl_camera_on_the_opencv_axes(cam2world):
    """habitat's camera looks along its -z with +y up: in the world, its -z must be the OpenCV
    +z (forward) column, its -y the OpenCV +y (down) column, its x the same x; the position is
    the camera centre. The quaternion is read back with scipy (x, y, z, w order)."""
    from scipy.spatial.transform import Rotation

    position, quat_xyzw = habitat_agent_pose(cam2world)
    R_habitat = Rotation.from_quat(quat_xyzw).as_matrix()
    np.testing.assert_allclose(position, cam2world[:3, 3], atol=1e-12)
    np.testing.assert_allclose(R_habitat @ [0, 0, -1], cam2world[:3, 2], atol=1e-9)
    np.testing.assert_allclose(R_habitat @ [0, -1, 0], cam2world[:3, 1], atol=1e-9)
    np.testing.assert_allclose(R_habitat @ [1, 0, 0], cam2world[:3, 0], atol=1e-9)
    assert np.linalg.norm(quat_xyzw) == pytest.approx(1.0)
    np.testing.assert_allclose(cam2world_from_habitat(position, quat_xyzw), cam2world, atol=1e-9)


def test_habitat_agent_pose_refuses_a_non_rigid_pose():
    with pytest.raises(ValueError, match="rigid"):
        habitat_agent_pose(np.diag([1.0, 1.0, -1.0, 1.0]))


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("change,rigid", [
    (lambda T: T, True),
    (lambda T: T + np.pad(np.full((3, 3), 2e-6), ((0, 1), (0, 1))), True),  # float noise within tolerance
    (lambda T: T @ np.diag([1.0, 1.0, -1.0, 1.0]), False),  # a reflection: det -1
    (lambda T: T @ np.diag([1.001, 1.0, 1.0, 1.0]), False),  # a scaled axis
    (lambda T: T + np.pad(np.array([[0.0, 1e-3, 0], [0, 0, 0], [0, 0, 0]]), ((0, 1), (0, 1))), False),  # sheared
    (lambda T: T + np.array([[0.0] * 4] * 3 + [[0.0, 0.0, 1e-3, 0.0]]), False),  # last row not 0 0 0 1
    (lambda T: T * np.array([[1.0] * 4] * 3 + [[1.0, 1.0, 1.0, 0.5]]), False),
])
def test_check_pose_accepts_rigid_transforms_only(change, rigid):
    """np.allclose's rule, written out for speed, on either side of its tolerance."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _rotation(4), [1.0, -2.0, 0.5]
    T = change(T)
    R = T[:3, :3]
    assert rigid == (np.allclose(R.T @ R, np.eye(3), atol=1e-5) and np.linalg.det(R) > 0
                     and np.allclose(T[3], [0, 0, 0, 1]))  # the case is what it says
    if rigid:
        np.testing.assert_array_equal(check_pose(T), T)
    else:
        with pytest.raises(ValueError, match="rigid"):
            check_pose(T)
    with pytest.raises(ValueError, match="finite"):
        check_pose(np.where(np.eye(4) > 0, np.nan, T))


def test_habitat_module_imports_without_habitat_sim():
    import datagen.sim.habitat as habitat_backend

    assert "conda install habitat-sim" in habitat_backend.INSTALL_HINT


@pytest.mark.skipif(importlib.util.find_spec("habitat_sim") is not None, reason="habitat_sim is installed here")
def test_habitat_backend_without_habitat_sim_says_how_to_install(tmp_path):
    with pytest.raises(SimulatorError, match="conda install habitat-sim headless -c conda-forge -c aihabitat"):
        open_scene(SceneDescription("x", tmp_path / "x.glb"), backend="habitat")
