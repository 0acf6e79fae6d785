"""The keyframe test at its thresholds, with poses built here: camera centres a known distance
apart under a keyframe pose far from the identity, and a known relative rotation."""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from slamformer.slam.keyframes import decide


def pose(rotvec_deg, centre) -> torch.Tensor:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = centre
    return torch.from_numpy(T)


P0 = pose([20.0, -35.0, 50.0], [1.0, -2.0, 3.0])  # far from the identity: the published test's flaw shows here


def test_the_distance_is_between_camera_centres_and_strictly_above_tau():
    step = np.array([0.3, 0.4, 0.0])  # 0.5 apart
    P1 = pose([20.0, -35.0, 50.0], np.array([1.0, -2.0, 3.0]) + step)
    d = decide(P0, P1, tau=0.5)
    assert math.isclose(d.distance, 0.5, rel_tol=1e-12) and d.rotation_deg < 1e-6
    assert not decide(P0, P1, tau=0.5 + 1e-9).is_keyframe and decide(P0, P1, tau=0.5 - 1e-9).is_keyframe
    assert not decide(P0, P1, tau=0.5 * (1 + 1e-12)).is_keyframe  # equal is not above
    # the published test (translation of world-to-camera) would measure R0^T step, of the same
    # norm here, but a rotation about the centre moves that column: the centre distance does not
    P1_turned = pose([20.0, -35.0, 80.0], [1.0, -2.0, 3.0])
    d = decide(P0, P1_turned, tau=0.01)
    assert d.distance < 1e-12 and not d.is_keyframe
    published = float((torch.linalg.inv(P1_turned)[:3, 3] - torch.linalg.inv(P0)[:3, 3]).norm())
    assert published > 1.0  # what the published comparison would have called motion


def test_the_rotation_threshold_is_off_at_zero_and_inclusive_when_set():
    R_rel = Rotation.from_rotvec(np.radians([0.0, 10.0, 0.0]))
    R1 = Rotation.from_rotvec(np.radians([20.0, -35.0, 50.0])) * R_rel
    P1 = pose(R1.as_rotvec(degrees=True), [1.0, -2.0, 3.0])
    d = decide(P0, P1, tau=1.0)
    assert math.isclose(d.rotation_deg, 10.0, abs_tol=1e-7) and not d.is_keyframe  # rotation test off (published)
    assert decide(P0, P1, tau=1.0, rotation_deg=10.0).is_keyframe
    assert not decide(P0, P1, tau=1.0, rotation_deg=10.0 + 1e-6).is_keyframe
    rel = d.relative_pose.numpy()
    np.testing.assert_allclose(rel[:3, :3], R_rel.as_matrix(), atol=1e-12)
