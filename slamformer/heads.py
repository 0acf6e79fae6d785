"""Prediction heads of the published network: per-frame transformer decoders and output heads.

- `TransformerDecoder`: Linear projection of the 2*dim map tokens, a few RoPE blocks with
  attention inside each frame only (no LayerScale, no q/k-norm), `linear_out`.
- `LinearPts3d`: per-patch Linear to out*p*p values, pixel-shuffled to full resolution.
- `ConvPointHead`: the V1.1 MoGe-style convolutional point head (three 2x transposed-conv
  upsamplers with residual conv blocks, normalised view-plane UV channels appended at every
  stage, bilinear resize to the image, two output branches: xy (2) and z (1)).
- `CameraHead`: residual MLPs on patch tokens, grid average pool, MLP, then in float32
  `fc_t` (3) and `fc_rot` (9) -> SO(3) by SVD; returns cam2world 4x4 (OpenCV axes).
Imports only torch.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from slamformer.layers import Block, maybe_checkpoint


def no_autocast(device: torch.device):
    """Disable autocast on `device` (meta tensors, used for shape checks, have no autocast)."""
    return torch.autocast(device_type="cpu" if device.type == "meta" else device.type, enabled=False)


class TransformerDecoder(nn.Module):
    def __init__(self, in_dim: int, dim: int, depth: int, num_heads: int, out_dim: int,
                 mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.projects = nn.Linear(in_dim, dim)
        self.blocks = nn.ModuleList([Block(dim, num_heads, mlp_ratio, qkv_bias=True) for _ in range(depth)])
        self.linear_out = nn.Linear(dim, out_dim)
        self.grad_checkpointing = False

    def forward(self, x: torch.Tensor, rope) -> torch.Tensor:
        """x (frames, P, in_dim) -> (frames, P, out_dim); attention within each frame."""
        x = self.projects(x)
        for blk in self.blocks:
            x = maybe_checkpoint(blk, x, rope, enabled=self.grad_checkpointing)
        return self.linear_out(x)


class LinearPts3d(nn.Module):
    def __init__(self, patch_size: int, dim: int, out_channels: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Linear(dim, out_channels * patch_size ** 2)

    def forward(self, tokens: torch.Tensor, grid_h: int, grid_w: int) -> torch.Tensor:
        """tokens (frames, h*w, dim) -> (frames, out, H, W)."""
        feat = self.proj(tokens).transpose(1, 2).reshape(tokens.shape[0], -1, grid_h, grid_w)
        return F.pixel_shuffle(feat, self.patch_size)


def view_plane_uv(width: int, height: int, aspect_ratio: float, dtype, device) -> torch.Tensor:
    """(2, height, width) UV grid spanning +-(width, height)/diagonal at pixel centres (MoGe)."""
    span_x = aspect_ratio / (1 + aspect_ratio ** 2) ** 0.5
    span_y = 1 / (1 + aspect_ratio ** 2) ** 0.5
    u = torch.linspace(-span_x * (width - 1) / width, span_x * (width - 1) / width, width,
                       dtype=dtype, device=device)
    v = torch.linspace(-span_y * (height - 1) / height, span_y * (height - 1) / height, height,
                       dtype=dtype, device=device)
    return torch.stack([u[None, :].expand(height, width), v[:, None].expand(height, width)], dim=0)


class ResidualConvBlock(nn.Module):
    """GroupNorm(1) -> ReLU -> conv3x3 -> GroupNorm(hidden/32) -> ReLU -> conv3x3, plus skip."""

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.GroupNorm(1, channels),
            nn.ReLU(),
            nn.Conv2d(channels, hidden, 3, padding=1, padding_mode="replicate"),
            nn.GroupNorm(max(hidden // 32, 1), hidden),
            nn.ReLU(),
            nn.Conv2d(hidden, channels, 3, padding=1, padding_mode="replicate"),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.layers(x)


class ConvPointHead(nn.Module):
    """V1.1 point head. Output: (xy (frames, 2, H, W), z_raw (frames, 1, H, W))."""

    def __init__(self, in_dim: int, dims: tuple[int, ...] = (256, 128, 64), num_res_blocks: int = 2,
                 hidden_mult: int = 2, last_channels: int = 32, out_channels: tuple[int, ...] = (2, 1),
                 patch_size: int = 14) -> None:
        super().__init__()
        self.patch_size = patch_size
        blocks = []
        for c_in, c_out in zip((in_dim,) + tuple(dims[:-1]), dims):
            upsampler = nn.Sequential(
                nn.ConvTranspose2d(c_in + 2, c_out, kernel_size=2, stride=2),
                nn.Conv2d(c_out, c_out, 3, padding=1, padding_mode="replicate"),
            )
            with torch.no_grad():  # start as nearest-neighbour upsampling: equal 2x2 taps (MoGe init)
                upsampler[0].weight.copy_(upsampler[0].weight[:, :, :1, :1].expand_as(upsampler[0].weight))
            res = [ResidualConvBlock(c_out, hidden_mult * c_out) for _ in range(num_res_blocks)]
            blocks.append(nn.Sequential(upsampler, *res))
        self.upsample_blocks = nn.ModuleList(blocks)
        self.output_block = nn.ModuleList([
            nn.Sequential(
                nn.Conv2d(dims[-1] + 2, last_channels, 3, padding=1, padding_mode="replicate"),
                nn.ReLU(),
                nn.Conv2d(last_channels, c, 1),
            ) for c in out_channels
        ])
        self.grad_checkpointing = False

    def _with_uv(self, x: torch.Tensor, aspect: float) -> torch.Tensor:
        uv = view_plane_uv(x.shape[-1], x.shape[-2], aspect, x.dtype, x.device)
        return torch.cat([x, uv.expand(x.shape[0], -1, -1, -1)], dim=1)

    def forward(self, tokens: torch.Tensor, grid_h: int, grid_w: int):
        H, W = grid_h * self.patch_size, grid_w * self.patch_size
        x = tokens.transpose(1, 2).reshape(tokens.shape[0], -1, grid_h, grid_w)
        for block in self.upsample_blocks:
            x = maybe_checkpoint(block, self._with_uv(x, W / H), enabled=self.grad_checkpointing)
        x = F.interpolate(x, (H, W), mode="bilinear", align_corners=False)
        x = self._with_uv(x, W / H)
        return tuple(maybe_checkpoint(b, x, enabled=self.grad_checkpointing) for b in self.output_block)


class ResMlpBlock(nn.Module):
    """Three Linear+ReLU layers with an identity skip (names res_conv1..3 as published)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.res_conv1 = nn.Linear(dim, dim)
        self.res_conv2 = nn.Linear(dim, dim)
        self.res_conv3 = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.res_conv1(x))
        y = F.relu(self.res_conv2(y))
        return x + F.relu(self.res_conv3(y))


class SpecialProcrustes(torch.autograd.Function):
    """R = U diag(1, 1, det(U Vh)) Vh for M = U S Vh (3x3, batched): the rotation nearest to M.

    The forward is the published one. The backward is written for R itself instead of going
    through `linalg.svd`'s backward, which differentiates U and Vh separately and carries
    1 / (s_i^2 - s_j^2) terms: they blow up as M approaches a rotation (all s_i -> 1), which
    is where a camera head converges, and gave gradient spikes of 1e4-1e5 in training from
    random weights. With P = U^T dM V, dR = U X V^T where, for i != j,
        X_ij = (P_ij - P_ji) / (s_i + s_j)              if d_i = d_j  (the usual case)
        X_ij = (P_ij + P_ji) / (s_i - s_j) * d_i        if d_i != d_j (a reflection was fixed)
    and X_ii = 0 (Levinson et al. 2020, "An analysis of SVD for deep rotation estimation").
    The usual case stays finite at repeated singular values."""

    @staticmethod
    def forward(ctx, m: torch.Tensor) -> torch.Tensor:
        # A non-finite input (a diverged step) gives a NaN rotation, so the loss is non-finite
        # and the trainer skips the step; `linalg.svd` would raise instead.
        # Branch-free (no data-dependent `if`): also traceable and runnable on the meta device.
        bad = ~torch.isfinite(m).all(dim=-1).all(dim=-1)
        m = torch.where(bad[..., None, None], torch.eye(3, dtype=m.dtype, device=m.device), m)
        u, s, vh = torch.linalg.svd(m)
        det = torch.linalg.det(u @ vh)
        u = torch.cat([u[..., :2], u[..., 2:] * det[..., None, None]], dim=-1)
        ctx.save_for_backward(u, s, vh, torch.sign(det))
        r = u @ vh
        return torch.where(bad[..., None, None], torch.full_like(r, float("nan")), r)

    @staticmethod
    def backward(ctx, grad_r: torch.Tensor) -> torch.Tensor:
        u_fixed, s, vh, det_sign = ctx.saved_tensors
        d = torch.ones_like(s)
        d[..., 2] = det_sign
        u = u_fixed * d[..., None, :]                      # the SVD's own U again
        a = u.transpose(-1, -2) @ grad_r @ vh.transpose(-1, -2)   # dL/dR in the singular bases
        si, sj = s[..., :, None], s[..., None, :]
        di, dj = d[..., :, None], d[..., None, :]
        tiny = torch.finfo(s.dtype).tiny
        plus = (si + sj).clamp_min(tiny)
        minus = si - sj
        minus = torch.where(minus.abs() < tiny, torch.full_like(minus, tiny), minus)
        same = di == dj
        # X_ij = alpha_ij P_ij + beta_ij P_ji; then dL/dP_kl = A_kl alpha_kl + A_lk beta_lk
        alpha = torch.where(same, dj / plus, di / minus)
        beta = torch.where(same, -dj / plus, di / minus)
        off = ~torch.eye(3, dtype=torch.bool, device=s.device)
        grad_p = (a * alpha + (a * beta).transpose(-1, -2)) * off
        return u @ grad_p @ vh


def svd_orthogonalize(m: torch.Tensor) -> torch.Tensor:
    """(..., 9) -> (..., 3, 3) rotation: rows L2-normalised, nearest SO(3) by SVD, det fix
    (the published forward; a backward that is stable near rotations: `SpecialProcrustes`)."""
    m = F.normalize(m.reshape(*m.shape[:-1], 3, 3), dim=-1)
    return SpecialProcrustes.apply(m)


class CameraHead(nn.Module):
    def __init__(self, dim: int = 512) -> None:
        super().__init__()
        self.res_conv = nn.ModuleList([ResMlpBlock(dim) for _ in range(2)])
        self.more_mlps = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU())
        self.fc_t = nn.Linear(dim, 3)
        self.fc_rot = nn.Linear(dim, 9)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens (frames, h*w, dim) patch tokens -> cam2world (frames, 4, 4), float32."""
        x = tokens
        for blk in self.res_conv:
            x = blk(x)
        x = self.more_mlps(x.mean(dim=1))  # average pool over the patch grid
        with no_autocast(x.device):
            x = x.float()
            t = F.linear(x, self.fc_t.weight.float(), self.fc_t.bias.float())
            rot = svd_orthogonalize(F.linear(x, self.fc_rot.weight.float(), self.fc_rot.bias.float()))
            top = torch.cat([rot, t[..., None]], dim=-1)
            bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], device=x.device).expand(x.shape[0], 1, 4)
            return torch.cat([top, bottom], dim=1)
