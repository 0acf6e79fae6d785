"""The network passes the SLAM runner needs beyond `slamformer.streaming`, built from the
model's public pieces (embed_images, decoder blocks, head decoders) without changing them:

- `pair_camera_poses`: the keyframe test's 2-frame pass, full attention between the two,
  no cache, camera decoder/head only (demo.py:159, 185; sf.py:424-434, 476-499);
- `decode_step`: a frontend pass of new frames on a KV cache *without* the heads (the
  published frontend never runs them);
- `pruned_backend`: the backend pass whose global attention reads only the kept K/V (all
  queries kept, attn.py:418-429); with every token kept it is `streaming.Backend`;
- `camera_poses` / `predict_chunked`: heads on map tokens, camera only or all of them in
  chunks of keyframes (heads are per frame, so chunking changes nothing).
Imports only torch and the model modules.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from slamformer.heads import no_autocast
from slamformer.model import SLAMFormer
from slamformer.streaming import KVCache


def camera_poses(model: SLAMFormer, map_tokens: torch.Tensor, image_size) -> torch.Tensor:
    """Camera decoder + head only: map tokens (B, N, P, 2C) -> cam2world (B, N, 4, 4), float32."""
    B, N, P, C2 = map_tokens.shape
    R = model.config.num_register_tokens
    rope = model.rope_tables(image_size, map_tokens.device, heads=True)
    hidden = model.camera_decoder(map_tokens.reshape(B * N, P, C2), rope)
    with no_autocast(map_tokens.device):
        return model.camera_head(hidden[:, R:].float()).reshape(B, N, 4, 4)


def pair_camera_poses(model: SLAMFormer, images: torch.Tensor) -> torch.Tensor:
    """images (B, 2, 3, H, W) -> cam2world (B, 2, 4, 4) of a joint full-attention pass."""
    image_size = tuple(images.shape[-2:])
    tokens = model.embed_images(images)
    map_tokens, _ = model.decoder.forward_cached(tokens, model.rope_tables(image_size, tokens.device), None)
    return camera_poses(model, map_tokens, image_size)


def decode_step(model: SLAMFormer, images: torch.Tensor, cache: KVCache | None) -> tuple[torch.Tensor, list]:
    """images (B, n, 3, H, W) attending to `cache` (None: jointly among themselves) ->
    (map tokens (B, n, P, 2C), their [(k, v)] per global block), no heads."""
    image_size = tuple(images.shape[-2:])
    tokens = model.embed_images(images)
    past = cache.as_past() if cache is not None else None
    return model.decoder.forward_cached(tokens, model.rope_tables(image_size, tokens.device), past)


def pruned_backend(model: SLAMFormer, map_tokens: torch.Tensor, image_size, keep: torch.Tensor) -> tuple[torch.Tensor, KVCache]:
    """Backend (full attention over all keyframes, no mask) whose global blocks attend only
    to the keys/values at the flat positions `keep`; returns (refined map tokens (B, N, P, 2C),
    the pruned cache). Mirrors `Decoder.forward_cached` + `Block.forward_cached` with an
    index_select before attention, as the published pruned backend does."""
    B, N, P, _ = map_tokens.shape
    C = model.config.dim
    rope = model.rope_tables(image_size, map_tokens.device)
    keep = keep.to(map_tokens.device).long()
    x = map_tokens[..., :C].to(model.register_token.dtype)
    keys, values = [], []
    for frame_blk, global_blk in model.decoder.pairs():
        frame_out = frame_blk(x.reshape(B * N, P, C), rope)
        h = frame_out.reshape(B, N * P, C)
        attn = global_blk.attn
        q, k, v = attn.project_qkv(global_blk.norm1(h), rope)
        k, v = k.index_select(2, keep), v.index_select(2, keep)
        h = h + global_blk.ls1(attn.output(F.scaled_dot_product_attention(q, k, v)))
        x = h + global_blk.ls2(global_blk.mlp(global_blk.norm2(h)))
        keys.append(k)
        values.append(v)
    out = torch.cat([frame_out.reshape(B, N, P, C), x.reshape(B, N, P, C)], dim=-1)
    counts = torch.bincount(keep // P, minlength=N).tolist()  # kept tokens per keyframe
    return out, KVCache(tuple(keys), tuple(values), tuple(counts), tuple(image_size))


def predict_chunked(model: SLAMFormer, map_tokens: torch.Tensor, image_size, chunk: int) -> dict:
    """`model.predict` over keyframe chunks, results moved to the CPU (float32)."""
    parts = []
    for start in range(0, map_tokens.shape[1], chunk):
        out = model.predict(map_tokens[:, start:start + chunk], image_size)
        parts.append({k: v.float().cpu() for k, v in out.items()})
    return {k: torch.cat([p[k] for p in parts], dim=1) for k in parts[0]}
