"""Torch twin of `slamformer.core.geometry` (same names, same conventions), for the model,
losses and evaluation. Differentiable where the maths is; batched over leading dimensions.
"""
from __future__ import annotations

import torch

GL_TO_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))


def se3_inverse(T: torch.Tensor) -> torch.Tensor:
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ t], dim=-1)
    bottom = torch.zeros_like(T[..., 3:, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def se3_compose(a2b: torch.Tensor, c2a: torch.Tensor) -> torch.Tensor:
    return a2b @ c2a


def relative_pose(cam2world_ref: torch.Tensor, cam2world: torch.Tensor) -> torch.Tensor:
    return se3_inverse(cam2world_ref) @ cam2world


def make_pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros(R.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def opengl_to_opencv(cam2world_gl: torch.Tensor) -> torch.Tensor:
    return cam2world_gl @ GL_TO_CV.to(cam2world_gl)


def opencv_to_opengl(cam2world_cv: torch.Tensor) -> torch.Tensor:
    return cam2world_cv @ GL_TO_CV.to(cam2world_cv)


def pixel_grid(height: int, width: int, dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device), torch.arange(width, dtype=dtype, device=device), indexing="ij"
    )
    return u, v


def unproject_depth(depth_m: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points (..., H, W, 3) from depth (..., H, W) and K (..., 3, 3)."""
    H, W = depth_m.shape[-2:]
    u, v = pixel_grid(H, W, dtype=depth_m.dtype, device=depth_m.device)
    K = K.to(depth_m.dtype)
    fx = K[..., 0, 0, None, None]
    fy = K[..., 1, 1, None, None]
    cx = K[..., 0, 2, None, None]
    cy = K[..., 1, 2, None, None]
    skew = K[..., 0, 1, None, None]
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    return torch.stack([x * depth_m, y * depth_m, depth_m], dim=-1)


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply (..., 4, 4) to points (..., M..., 3); T's batch dims must lead the points'."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    extra = points.dim() - 1 - (T.dim() - 2)
    for _ in range(extra):
        R = R.unsqueeze(-3)
        t = t.unsqueeze(-2)
    return (R @ points.unsqueeze(-1)).squeeze(-1) + t


def depth_to_world_points(depth_m: torch.Tensor, K: torch.Tensor, cam2world: torch.Tensor) -> torch.Tensor:
    return transform_points(cam2world.to(depth_m.dtype), unproject_depth(depth_m, K))


def project_points(points: torch.Tensor, K: torch.Tensor, cam2world: torch.Tensor | None = None):
    """Project (..., M, 3) world points; returns (uv (..., M, 2), z (..., M)); z <= 0 gives nan uv."""
    if cam2world is not None:
        points = transform_points(se3_inverse(cam2world).to(points.dtype), points)
    z = points[..., 2]
    proj = points @ K.to(points.dtype).transpose(-1, -2) if K.dim() == 2 else (K.to(points.dtype) @ points.transpose(-1, -2)).transpose(-1, -2)
    uv = proj[..., :2] / proj[..., 2:3]
    uv = torch.where((z > 0)[..., None], uv, torch.full_like(uv, float("nan")))
    return uv, z


def quat_wxyz_to_matrix(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def quat_xyzw_to_matrix(q: torch.Tensor) -> torch.Tensor:
    return quat_wxyz_to_matrix(torch.cat([q[..., 3:4], q[..., :3]], dim=-1))


def matrix_to_quat_wxyz(R: torch.Tensor) -> torch.Tensor:
    """Rotation (..., 3, 3) -> (w, x, y, z), w >= 0; branch-free (max over the four candidates)."""
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # |q_i| from the diagonal; pick the largest for numerical stability.
    four_sq = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    # sqrt with a zero gradient where its argument is <= 0: the unselected candidates of an
    # identity rotation sit exactly at 0, where sqrt's infinite slope would turn the zero
    # upstream gradient into NaN (the camera loss differentiates through this).
    positive = four_sq > 0
    abs_q = 0.5 * torch.where(positive, torch.sqrt(torch.where(positive, four_sq, torch.ones_like(four_sq))),
                              torch.zeros_like(four_sq))
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s01, s02, s12 = m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1]
    cands = torch.stack(
        [
            torch.stack([four_sq[..., 0], d21, d02, d10], -1),
            torch.stack([d21, four_sq[..., 1], s01, s02], -1),
            torch.stack([d02, s01, four_sq[..., 2], s12], -1),
            torch.stack([d10, s02, s12, four_sq[..., 3]], -1),
        ],
        -2,
    ) / (4 * abs_q.clamp_min(1e-12))[..., None]
    idx = abs_q.argmax(-1)
    q = torch.gather(cands, -2, idx[..., None, None].expand(*idx.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def matrix_to_quat_xyzw(R: torch.Tensor) -> torch.Tensor:
    q = matrix_to_quat_wxyz(R)
    return torch.cat([q[..., 1:], q[..., :1]], dim=-1)


def rotation_angle_deg(R: torch.Tensor) -> torch.Tensor:
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))


def umeyama_sim3(src: torch.Tensor, dst: torch.Tensor, with_scale: bool = True):
    """Batched Umeyama: src, dst (..., N, 3) -> scale (...), R (..., 3, 3), t (..., 3) with
    dst ~= scale * R @ src + t."""
    mu_s, mu_d = src.mean(-2, keepdim=True), dst.mean(-2, keepdim=True)
    xs, xd = src - mu_s, dst - mu_d
    n = src.shape[-2]
    cov = xd.transpose(-1, -2) @ xs / n
    U, D, Vt = torch.linalg.svd(cov)
    sign = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vt))
    S = torch.ones_like(D)
    S[..., 2] = torch.where(sign < 0, -1.0, 1.0).to(D)
    R = U @ torch.diag_embed(S) @ Vt
    var_s = (xs**2).sum((-1, -2)) / n
    scale = (D * S).sum(-1) / var_s if with_scale else torch.ones_like(var_s)
    t = mu_d.squeeze(-2) - scale[..., None] * (R @ mu_s.squeeze(-2)[..., None]).squeeze(-1)
    return scale, R, t


def make_intrinsics(fx, fy, cx, cy, dtype=torch.float64) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


def scale_intrinsics(K: torch.Tensor, scale_x: float, scale_y: float) -> torch.Tensor:
    K = K.clone()
    K[..., 0, 0] *= scale_x
    K[..., 0, 1] *= scale_x
    K[..., 1, 1] *= scale_y
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * scale_x - 0.5
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * scale_y - 0.5
    return K


def crop_intrinsics(K: torch.Tensor, x0: float, y0: float) -> torch.Tensor:
    K = K.clone()
    K[..., 0, 2] -= x0
    K[..., 1, 2] -= y0
    return K
