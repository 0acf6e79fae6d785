"""Camera and pose geometry in numpy (float64 by default).

Conventions (see DESIGN.md): metres; world frame Y-up; cameras in OpenCV axes (x right, y down,
z forward); poses are camera-to-world 4x4; intrinsics are 3x3 pixel matrices with pixel centres
at integer coordinates; depth is z along the optical axis, 0 = invalid.
All functions accept leading batch dimensions where it makes sense. No torch here: datagen uses
this module. `slamformer.geometry` is the torch twin with the same names.
"""
from __future__ import annotations

import numpy as np

# Right-multiplying a camera-to-world pose by this flips the camera's y and z axes:
# OpenGL/habitat camera (x right, y up, z back) <-> OpenCV camera (x right, y down, z forward).
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) using R^T, not a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def se3_compose(a2b: np.ndarray, c2a: np.ndarray) -> np.ndarray:
    """Compose transforms: (a->b) after (c->a) gives (c->b)."""
    return np.asarray(a2b) @ np.asarray(c2a)


def relative_pose(cam2world_ref: np.ndarray, cam2world: np.ndarray) -> np.ndarray:
    """Pose of `cam2world`'s camera expressed in the reference camera's frame (cam->ref)."""
    return se3_inverse(cam2world_ref) @ np.asarray(cam2world)


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build (..., 4, 4) from rotation (..., 3, 3) and translation (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def opengl_to_opencv(cam2world_gl: np.ndarray) -> np.ndarray:
    """Camera-to-world with an OpenGL camera (y up, z back) -> the same camera in OpenCV axes."""
    return np.asarray(cam2world_gl, dtype=np.float64) @ GL_TO_CV


def opencv_to_opengl(cam2world_cv: np.ndarray) -> np.ndarray:
    """Inverse of `opengl_to_opencv` (the flip is its own inverse)."""
    return np.asarray(cam2world_cv, dtype=np.float64) @ GL_TO_CV


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixel-centre coordinates (u, v), each (H, W) float64."""
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    return u, v


def unproject_depth(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (H, W, 3) from z-depth (H, W) and intrinsics K (3, 3).
    Invalid pixels (depth 0) give the point (0, 0, 0)."""
    depth_m = np.asarray(depth_m, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    u, v = pixel_grid(*depth_m.shape)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    return np.stack([x * depth_m, y * depth_m, depth_m], axis=-1)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (..., 3)."""
    T = np.asarray(T, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def depth_to_world_points(depth_m: np.ndarray, K: np.ndarray, cam2world: np.ndarray) -> np.ndarray:
    """World points (H, W, 3) of every pixel; invalid pixels map to the camera centre."""
    return transform_points(cam2world, unproject_depth(depth_m, K))


def project_points(points_world: np.ndarray, K: np.ndarray, cam2world: np.ndarray | None = None):
    """Project world points (..., 3) into the camera. Returns (uv (..., 2), z (...,)).
    With `cam2world` None the points are already in the camera frame. Points with z <= 0 get
    uv = nan."""
    pts = np.asarray(points_world, dtype=np.float64)
    if cam2world is not None:
        pts = transform_points(se3_inverse(cam2world), pts)
    K = np.asarray(K, dtype=np.float64)
    z = pts[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = pts @ K.T
        uv = proj[..., :2] / proj[..., 2:3]
    uv[z <= 0] = np.nan
    return uv, z


# ---------------------------------------------------------------- quaternions
def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (..., 4) ordered (w, x, y, z) -> rotation (..., 3, 3). Normalises."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion(s) ordered (x, y, z, w) (TUM, scipy) -> rotation (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    return quat_wxyz_to_matrix(np.concatenate([q[..., 3:4], q[..., :3]], axis=-1))


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif m[1, 1] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[i] = -q if q[0] < 0 else q
    return out.reshape(R.shape[:-2] + (4,))


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) -> unit quaternion (x, y, z, w) with w >= 0."""
    q = matrix_to_quat_wxyz(R)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of rotation(s) (..., 3, 3) in degrees."""
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


# ---------------------------------------------------------------- alignment
def umeyama_sim3(src: np.ndarray, dst: np.ndarray, with_scale: bool = True):
    """Least-squares similarity (s, R, t) with dst ~= s * R @ src + t (Umeyama 1991).

    src, dst: (N, 3) corresponding points, N >= 3 and not collinear. Returns
    (scale float, R (3, 3), t (3,)). With `with_scale` False the scale is fixed to 1 (SE(3)).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError(f"umeyama_sim3 needs two (N>=3, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    mu_src, mu_dst = src.mean(0), dst.mean(0)
    xs, xd = src - mu_src, dst - mu_dst
    cov = xd.T @ xs / src.shape[0]
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_src = (xs**2).sum() / src.shape[0]
    scale = float(np.trace(np.diag(D) @ S) / var_src) if with_scale else 1.0
    t = mu_dst - scale * R @ mu_src
    return scale, R, t


def sim3_matrix(scale: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 matrix of x -> s R x + t."""
    T = make_pose(scale * np.asarray(R), t)
    return T


# ---------------------------------------------------------------- intrinsics
def make_intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, scale_x: float, scale_y: float) -> np.ndarray:
    """Intrinsics after resizing an image by (scale_x, scale_y).

    Pixel centres sit at integer coordinates, so a pixel edge is at -0.5: the principal point
    maps as c' = (c + 0.5) * s - 0.5. Focal lengths scale by s."""
    K = np.array(K, dtype=np.float64)
    K[0, 0] *= scale_x
    K[0, 1] *= scale_x
    K[1, 1] *= scale_y
    K[0, 2] = (K[0, 2] + 0.5) * scale_x - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * scale_y - 0.5
    return K


def crop_intrinsics(K: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """Intrinsics of the crop whose top-left pixel is (x0, y0) of the original image."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return K
