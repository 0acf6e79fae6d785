"""SLAM-Former: the published network (DINOv2 encoder, 36-block frame/global decoder, point,
confidence and camera heads) with its three attention modes, in named sizes.

`SLAMFormer(SLAMFormerConfig.named("large"))` is module-for-module the published SLAM-Former
v1 / Pi3 network (`conv_point_head=True`: the V1.1 point head); `tiny` and `small` are the same
code at CPU-test sizes. Map tokens have 2 * decoder-width channels: [block -2 | block -1].

Forward (images float in [0, 1], H and W multiples of the patch size):
    model(images, mode="causal")                      # frontend
    model(images, mode="mixed", map_tokens=T)         # frames [0, N//2) enter as T[..., :C]
    model(mode="full", map_tokens=T, image_size=(H, W))  # backend on map tokens
The streaming (KV-cache) forms are in `slamformer.streaming`; checkpoint import in
`slamformer.checkpoint`. Imports only torch; never `datagen` or `training`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from slamformer.decoder import Decoder
from slamformer.encoder import DinoVisionTransformer
from slamformer.heads import CameraHead, ConvPointHead, LinearPts3d, TransformerDecoder, no_autocast
from slamformer.layers import RotaryEmbedding2D, patch_positions
from slamformer.masks import MODES, FrameMask, resolve_impl

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class SLAMFormerConfig:
    patch_size: int = 14
    # encoder (DINOv2 ViT with registers)
    enc_dim: int = 1024
    enc_depth: int = 24
    enc_heads: int = 16
    enc_registers: int = 4
    enc_pos_grid: int = 37  # position table grid: 518 px / 14
    # decoder
    dim: int = 1024
    depth: int = 36
    heads: int = 16
    mlp_ratio: float = 4.0
    layerscale_init: float = 0.01
    # std of the truncated-normal init of every Linear outside the encoder (published: 0.02).
    # 0 = 0.02 * sqrt(1024 / dim): the published value at the published width and the same
    # per-layer gain at smaller ones (0.02 at width 64 shrinks a signal 6x per layer; a random
    # tiny model's depth map was flat to 0.5 % and took ~150 steps of growing weights to move).
    # configs/train/tiny.yaml trains with 0 (model.init_std); the default keeps 0.02.
    init_std: float = 0.02
    num_register_tokens: int = 5
    rope_base: float = 100.0
    # head decoders and heads
    head_dim: int = 1024
    head_depth: int = 5
    head_heads: int = 16
    point_out: int = 1024
    camera_out: int = 512
    conv_point_head: bool = False
    conv_dims: tuple[int, ...] = (256, 128, 64)
    conv_last_channels: int = 32
    # global-attention executor: "auto" (flex on CUDA, frame blocks elsewhere), "dense",
    # "flex" or "blocks"; all compute the same function.
    attn_impl: str = "auto"

    @classmethod
    def named(cls, name: str, **overrides) -> "SLAMFormerConfig":
        if name not in _SIZES:
            raise ValueError(f"unknown SLAMFormer size {name!r}; known: {sorted(_SIZES)}")
        return dataclasses.replace(_SIZES[name], **overrides)


_SIZES = {
    "large": SLAMFormerConfig(),
    # CPU benchmark / demo size: 64-wide heads, 8 decoder blocks.
    "small": SLAMFormerConfig(enc_dim=192, enc_depth=6, enc_heads=3, enc_pos_grid=16,
                              dim=192, depth=8, heads=3, head_dim=192, head_depth=2, head_heads=3,
                              point_out=192, camera_out=128, conv_dims=(64, 32, 32),
                              conv_last_channels=16),
    # CPU test size: seconds per forward on two cores.
    "tiny": SLAMFormerConfig(enc_dim=64, enc_depth=2, enc_heads=2, enc_registers=2, enc_pos_grid=8,
                             dim=64, depth=4, heads=4, head_dim=64, head_depth=1, head_heads=4,
                             point_out=64, camera_out=32, conv_dims=(32, 16, 16),
                             conv_last_channels=8),
}
SIZES = tuple(_SIZES)


class SLAMFormer(nn.Module):
    def __init__(self, config: SLAMFormerConfig | str = "large", **overrides) -> None:
        super().__init__()
        if isinstance(config, str):
            config = SLAMFormerConfig.named(config, **overrides)
        elif overrides:
            config = dataclasses.replace(config, **overrides)
        self.config = c = config
        R = c.num_register_tokens
        # Registration order = published state-dict order.
        self.register_token = nn.Parameter(torch.zeros(1, 1, R, c.dim))
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        self.encoder = DinoVisionTransformer(c.patch_size, c.enc_dim, c.enc_depth, c.enc_heads,
                                             c.mlp_ratio, c.enc_registers, c.enc_pos_grid)
        if c.enc_dim != c.dim:
            raise ValueError(f"encoder width {c.enc_dim} must equal decoder width {c.dim} "
                             "(the published network has no projection between them)")
        self.decoder = Decoder(c.dim, c.depth, c.heads, c.mlp_ratio, c.layerscale_init)
        self.point_decoder = TransformerDecoder(2 * c.dim, c.head_dim, c.head_depth, c.head_heads, c.point_out)
        if c.conv_point_head:
            self.point_head = ConvPointHead(c.point_out, c.conv_dims, last_channels=c.conv_last_channels,
                                            patch_size=c.patch_size)
        else:
            self.point_head = LinearPts3d(c.patch_size, c.point_out, 3)
        self.conf_decoder = TransformerDecoder(2 * c.dim, c.head_dim, c.head_depth, c.head_heads, c.point_out)
        self.conf_head = LinearPts3d(c.patch_size, c.point_out, 1)
        self.camera_decoder = TransformerDecoder(2 * c.dim, c.head_dim, c.head_depth, c.head_heads, c.camera_out)
        self.camera_head = CameraHead(c.camera_out)
        self.rope = RotaryEmbedding2D(c.dim // c.heads, c.rope_base)
        self.head_rope = RotaryEmbedding2D(c.head_dim // c.head_heads, c.rope_base)
        self.reset_parameters()

    # ------------------------------------------------------------------ init / sizes
    def reset_parameters(self) -> None:
        std = self.config.init_std or 0.02 * (1024 / self.config.dim) ** 0.5
        for name, m in self.named_modules():
            if name.startswith("encoder"):
                continue
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=std)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.register_token, std=1e-6)

    def tokens_per_frame(self, image_size: tuple[int, int]) -> int:
        H, W = image_size
        p = self.config.patch_size
        return self.config.num_register_tokens + (H // p) * (W // p)

    def _check_image_size(self, H: int, W: int) -> None:
        p = self.config.patch_size
        if H % p or W % p or H <= 0 or W <= 0:
            raise ValueError(f"image size {H}x{W} must be positive multiples of the patch size {p}")

    def _check_map_tokens(self, map_tokens: torch.Tensor, image_size, min_frames: int) -> None:
        P, C2 = self.tokens_per_frame(image_size), 2 * self.config.dim
        if map_tokens.dim() != 4 or map_tokens.shape[2:] != (P, C2) or map_tokens.shape[1] < min_frames:
            raise ValueError(f"map_tokens must be (B, >={min_frames}, {P}, {C2}) for image size "
                             f"{tuple(image_size)}, got {tuple(map_tokens.shape)}")

    # ------------------------------------------------------------------ pieces
    def rope_tables(self, image_size: tuple[int, int], device, heads: bool = False):
        """(cos, sin) of one frame's P tokens, float32, for decoder or head attention."""
        p = self.config.patch_size
        pos = patch_positions(image_size[0] // p, image_size[1] // p, self.config.num_register_tokens, device)
        return (self.head_rope if heads else self.rope).tables(pos)

    def embed_images(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, n, 3, H, W) in [0, 1] -> decoder input tokens (B, n, P, C):
        the registers followed by the encoder's patch tokens."""
        B, n, _, H, W = images.shape
        self._check_image_size(H, W)
        x = (images.reshape(B * n, 3, H, W) - self.image_mean) / self.image_std
        patches = self.encoder(x).reshape(B, n, -1, self.config.dim)
        registers = self.register_token.expand(B, n, -1, -1).to(patches.dtype)
        return torch.cat([registers, patches], dim=2)

    def predict(self, map_tokens: torch.Tensor, image_size: tuple[int, int]) -> dict:
        """Heads on map tokens (B, N, P, 2C): local_points, conf, camera_poses, points."""
        B, N, P, C2 = map_tokens.shape
        H, W = image_size
        p, R = self.config.patch_size, self.config.num_register_tokens
        h, w = H // p, W // p
        rope = self.rope_tables(image_size, map_tokens.device, heads=True)
        x = map_tokens.reshape(B * N, P, C2)
        point_hidden = self.point_decoder(x, rope)
        conf_hidden = self.conf_decoder(x, rope)
        camera_hidden = self.camera_decoder(x, rope)
        # The output heads and the geometry run in float32 (as published), autocast or not.
        with no_autocast(map_tokens.device):
            if self.config.conv_point_head:
                xy, z_raw = self.point_head(point_hidden[:, R:].float(), h, w)
                z_raw = z_raw.clamp(max=15.0)
            else:
                raw = self.point_head(point_hidden[:, R:].float(), h, w)
                xy, z_raw = raw[:, :2], raw[:, 2:]
            z = torch.exp(z_raw)
            local_points = torch.cat([xy * z, z], dim=1).permute(0, 2, 3, 1).reshape(B, N, H, W, 3)
            conf = self.conf_head(conf_hidden[:, R:].float(), h, w).reshape(B, N, H, W)
            camera_poses = self.camera_head(camera_hidden[:, R:].float()).reshape(B, N, 4, 4)
            points = (torch.einsum("bnij,bnhwj->bnhwi", camera_poses[..., :3, :3], local_points)
                      + camera_poses[:, :, None, None, :3, 3])
        return {"local_points": local_points, "conf": conf, "camera_poses": camera_poses, "points": points}

    # ------------------------------------------------------------------ forward
    def forward(self, images: torch.Tensor | None = None, mode: str = "causal",
                map_tokens: torch.Tensor | None = None, image_size: tuple[int, int] | None = None,
                attn_impl: str | None = None) -> dict:
        """Batched pass in one of the three modes; returns local_points (B,N,H,W,3),
        conf (B,N,H,W), camera_poses (B,N,4,4 cam2world), points (B,N,H,W,3) and
        map_tokens (B,N,P,2C). `attn_impl` overrides the config's executor (e.g. "dense")."""
        C = self.config.dim
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")
        if mode in ("causal", "mixed"):
            if images is None or images.dim() != 5 or images.shape[2] != 3:
                raise ValueError(f"mode {mode!r} needs images (B, N, 3, H, W), got "
                                 f"{None if images is None else tuple(images.shape)}")
            N, image_size = images.shape[1], tuple(images.shape[-2:])
        else:
            if map_tokens is None:
                raise ValueError("mode 'full' needs map_tokens (B, N, P, 2C)")
            if image_size is None:
                if images is None:
                    raise ValueError("mode 'full' needs image_size=(H, W) (or images)")
                image_size = tuple(images.shape[-2:])
            N = map_tokens.shape[1]
        self._check_image_size(*image_size)
        split = N // 2
        if mode == "causal":
            tokens = self.embed_images(images)
        elif mode == "mixed":
            if map_tokens is None:
                raise ValueError("mode 'mixed' needs map_tokens for frames [0, N//2)")
            self._check_map_tokens(map_tokens, image_size, split)
            # First half: the block -2 (frame block) half of earlier map tokens; second half: images.
            tokens = torch.cat([map_tokens[:, :split, :, :C].to(self.register_token.dtype),
                                self.embed_images(images[:, split:])], dim=1)
        else:
            self._check_map_tokens(map_tokens, image_size, N)
            tokens = map_tokens[..., :C]
        P = tokens.shape[2]
        mask = FrameMask(mode, N, P, split, resolve_impl(attn_impl or self.config.attn_impl, tokens.device))
        rope = self.rope_tables(image_size, tokens.device)
        out_tokens = self.decoder(tokens, rope, mask)
        out = self.predict(out_tokens, image_size)
        out["map_tokens"] = out_tokens
        return out

    # ------------------------------------------------------------------ training affordances
    def set_grad_checkpointing(self, decoder: bool = True, heads: bool = True, encoder: bool = False) -> None:
        """Recompute activations in backward: decoder blocks, head-decoder blocks and conv head."""
        self.decoder.grad_checkpointing = decoder
        self.encoder.grad_checkpointing = encoder
        for m in (self.point_decoder, self.conf_decoder, self.camera_decoder, self.point_head):
            if hasattr(m, "grad_checkpointing"):
                m.grad_checkpointing = heads

    def freeze(self, encoder: bool = True, register_token: bool = True, camera: bool = False) -> list[str]:
        """Freeze parts for fine-tuning; returns the frozen parameter names.

        The published training freezes the encoder (and its registers); the paper also freezes
        the camera head (`camera=True`: camera_decoder and camera_head), the published code
        does not. Frozen modules are not put in eval mode: they hold no dropout or batch norm."""
        prefixes = []
        if encoder:
            prefixes.append("encoder.")
        if register_token:
            prefixes.append("register_token")
        if camera:
            prefixes += ["camera_decoder.", "camera_head."]
        frozen = []
        for name, param in self.named_parameters():
            if any(name.startswith(pfx) for pfx in prefixes):
                param.requires_grad_(False)
                frozen.append(name)
        return frozen


def full_mode_input(causal_map_tokens: torch.Tensor, mixed_map_tokens: torch.Tensor) -> torch.Tensor:
    """Mode 3's input in the published three-mode step: mode 1's map tokens for frames
    [0, N//2) and mode 2's for [N//2, N)."""
    split = causal_map_tokens.shape[1] // 2
    return torch.cat([causal_map_tokens[:, :split], mixed_map_tokens[:, split:]], dim=1)


def slamformer_tiny(**overrides) -> SLAMFormer:
    return SLAMFormer(SLAMFormerConfig.named("tiny", **overrides))


def slamformer_small(**overrides) -> SLAMFormer:
    return SLAMFormer(SLAMFormerConfig.named("small", **overrides))


def slamformer_large(**overrides) -> SLAMFormer:
    return SLAMFormer(SLAMFormerConfig.named("large", **overrides))
