"""Shared transformer layers of the SLAM-Former network (DINOv2 style: one small file per layer).

Imports only torch; never `datagen` or `training`.
"""
from slamformer.layers.attention import Attention, scaled_dot_product_attention
from slamformer.layers.block import Block, maybe_checkpoint
from slamformer.layers.layer_scale import LayerScale
from slamformer.layers.mlp import Mlp
from slamformer.layers.patch_embed import PatchEmbed
from slamformer.layers.rope import RotaryEmbedding2D, patch_positions

__all__ = [
    "Attention", "Block", "LayerScale", "Mlp", "PatchEmbed", "RotaryEmbedding2D",
    "maybe_checkpoint", "patch_positions", "scaled_dot_product_attention",
]
