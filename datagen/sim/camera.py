"""Camera checks shared by the simulator backends, the mapping of an OpenCV pinhole onto
habitat-sim's centred, square-pixel camera, and `look_at` (a cam2world from eye and target).
Pure numpy (and slamformer.core); imports no backend.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slamformer.core.geometry import GL_TO_CV, make_intrinsics, matrix_to_quat_xyzw, quat_xyzw_to_matrix


_EYE3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def check_intrinsics(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Validate a 3x3 pinhole matrix and image size; returns K as float64."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(K[1:, 0] != 0) or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(f"K is not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0: {K.tolist()}")
    if int(width) != width or int(height) != height or width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive integers, got {width}x{height}")
    return K


def check_pose(cam2world: np.ndarray) -> np.ndarray:
    """Validate a 4x4 rigid camera-to-world pose; returns it as float64."""
    T = np.asarray(cam2world, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"cam2world must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    # np.allclose's rule |a - b| <= atol + 1e-5 |b| and the determinant, written out: this runs
    # for every rendered frame, and allclose twice plus linalg.det cost ~80 us (~3 % of a
    # procedural frame at 224x224), this ~20 us
    r = R.tolist()
    det = (r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
           + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]))
    orthonormal = (np.abs(R.T @ R - _EYE3) <= 1e-5 + 1e-5 * _EYE3).all()
    last_row = (np.abs(T[3] - _LAST_ROW) <= 1e-8 + 1e-5 * _LAST_ROW).all()
    if not orthonormal or det < 0 or not last_row:
        raise ValueError("cam2world is not a rigid transform (rotation must be orthonormal, det +1, last row 0 0 0 1)")
    return T


def habitat_agent_pose(cam2world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV camera-to-world (x right, y down, z forward) -> the habitat agent state that puts a
    sensor at the agent's origin there: (position (3,), rotation quaternion (x, y, z, w)).

    habitat's camera is OpenGL-like (y up, z back), so its axes in the world are the OpenCV
    columns with y and z negated: R_habitat = R_cv @ diag(1, -1, -1) (a change of the camera's
    own axes, hence on the right). The position is the camera centre, unchanged."""
    T = check_pose(cam2world)
    R_gl = T[:3, :3] @ GL_TO_CV[:3, :3]
    return T[:3, 3].copy(), matrix_to_quat_xyzw(R_gl)


def cam2world_from_habitat(position: np.ndarray, rotation_xyzw: np.ndarray) -> np.ndarray:
    """Inverse of `habitat_agent_pose`: habitat agent position and xyzw quaternion -> OpenCV
    camera-to-world 4x4 float64."""
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(np.asarray(rotation_xyzw, dtype=np.float64)) @ GL_TO_CV[:3, :3]
    T[:3, 3] = np.asarray(position, dtype=np.float64).reshape(3)
    return T


@dataclass(frozen=True)
class CenteredCrop:
    """A centred square-pixel pinhole (what habitat-sim renders) and the crop that turns its
    image into the requested one: render `render_width` x `render_height` with horizontal field
    of view `hfov_deg`, then take rows y0:y0+height, columns x0:x0+width."""

    render_width: int
    render_height: int
    hfov_deg: float
    x0: int
    y0: int
    width: int
    height: int

    def crop(self, image: np.ndarray) -> np.ndarray:
        return image[self.y0:self.y0 + self.height, self.x0:self.x0 + self.width]


def centered_crop_for(K: np.ndarray, width: int, height: int, max_side: int = 8192) -> CenteredCrop:
    """How to honour K exactly with a centred, square-pixel camera, or ValueError saying why not.

    The centred camera of size W' has its principal point at (W' - 1) / 2 (pixel centres at
    integers); cropping at column x0 moves it to (W' - 1) / 2 - x0, so cx must be a multiple of
    0.5 (likewise cy) and fx must equal fy, with no skew. Resampling could fake other K but
    would not be exact, so those are refused.
    """
    K = check_intrinsics(K, width, height)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    if skew != 0:
        raise ValueError(f"habitat-sim's camera has no skew; K has skew {skew}")
    if not math.isclose(fx, fy, rel_tol=1e-9, abs_tol=1e-9):
        raise ValueError(f"habitat-sim's camera has square pixels: fx ({fx}) must equal fy ({fy})")
    two_cx, two_cy = 2.0 * cx, 2.0 * cy
    if abs(two_cx - round(two_cx)) > 1e-6 or abs(two_cy - round(two_cy)) > 1e-6:
        raise ValueError(f"habitat-sim renders a centred camera, so a crop can only place the principal point on a "
                         f"half-pixel grid; got cx={cx}, cy={cy}")
    two_cx, two_cy = int(round(two_cx)), int(round(two_cy))
    if two_cx < 0 or two_cy < 0:
        raise ValueError(f"principal point ({cx}, {cy}) is left of / above the image")
    x0 = max(0, width - 1 - two_cx)
    y0 = max(0, height - 1 - two_cy)
    render_w, render_h = two_cx + 2 * x0 + 1, two_cy + 2 * y0 + 1
    if max(render_w, render_h) > max_side:
        raise ValueError(f"principal point ({cx}, {cy}) is too far off centre: the centred render would be "
                         f"{render_w}x{render_h} pixels")
    hfov = math.degrees(2.0 * math.atan(render_w / (2.0 * fx)))
    return CenteredCrop(render_w, render_h, hfov, x0, y0, int(width), int(height))


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """OpenCV cam2world (x right, y down, z forward) looking from eye to target, world Y-up."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)  # right = forward x up for a y-down camera
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


def centered_pinhole(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """K of a centred, square-pixel pinhole with horizontal field of view `hfov_deg`:
    fx = fy = (W / 2) / tan(hfov / 2), principal point ((W - 1) / 2, (H - 1) / 2) (pixel
    centres at integer coordinates)."""
    f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    return make_intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def centered_intrinsics(crop: CenteredCrop) -> np.ndarray:
    """K of the centred render described by `crop` (focal from hfov, principal point at the centre)."""
    return centered_pinhole(crop.render_width, crop.render_height, crop.hfov_deg)
