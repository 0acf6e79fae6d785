"""Texture sampling shared by the builtin renderer's kernels (ray casting and rasterisation).
Torch-free.

Both kernels shade a hit the same way, so an image does not depend on which engine found the
surface: the mip level nearest to the pixel's footprint in texels (`footprint_mip_level`), then a
bilinear lookup with wrap-around (glTF's default REPEAT), texel centres at half-integers, row =
(1 - v) * height (trimesh's V points up, images start at the top). Texels are packed one per
int64 with each channel in its own TEXEL_LANE-bit lane (datagen.sim.render_mesh.pack_texels), so
the filter weights all three channels with one integer multiply-add per texel.
"""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(nogil=True, cache=True, inline="always")
def mip_level_squared(num, den, top_level):
    """The level nearest to log2(texels) for a footprint of texels^2 = sqrt(num / den) level-0
    texels squared (num, den > 0), at most top_level: texels in [2^(L - 1/2), 2^(L + 1/2))
    means texels^2 in [2^(2L - 1), 2^(2L + 1)), compared as num >= bound^2 den, so neither a
    division, a square root nor a libm log2 is needed (GL's NEAREST_MIPMAP selection)."""
    lvl = 0
    bound2 = 4.0
    while num >= bound2 * den and lvl < top_level:
        lvl += 1
        bound2 *= 16.0
    return lvl


MIN_COS2_INCIDENCE = 0.0025  # cos^2 of the incidence clamped here (cos >= 0.05): grazing views


@numba.njit(nogil=True, cache=True, inline="always")
def footprint_mip_level(fp4, dd, dn2, top_level):
    """The mip level of a pixel whose footprint on a fronto-parallel plane is fp level-0 texels
    (fp4 = fp^4), seen at incidence cos = |d.n| / sqrt(dd) (dn2 = (d.n)^2, dd = |d|^2 |n|^2): an
    isotropic footprint texels^2 = fp^2 / cos, cos^2 clamped at MIN_COS2_INCIDENCE, compared as
    texels^4 so that neither a division nor a square root is needed."""
    return mip_level_squared(fp4 * dd, max(dn2, MIN_COS2_INCIDENCE * dd), top_level)


SUBTEXEL_BITS = 6  # bilinear weights in 1/64 of a texel, as GPUs filter (D3D asks for >= 6 bits)
_ONE = 1 << SUBTEXEL_BITS
# bits per channel in a packed texel: 255 * 64 * 64 < 2^21, so the weighted sum of four texels
# never carries from one channel into the next
TEXEL_LANE = 21


@numba.njit(nogil=True, cache=True, inline="always")
def sample_bilinear(tex_texels, off, w, h, tu, tv):
    """(r, g, b) as floats in [0, 255] at UV (tu, tv) of the level of w x h texels starting at
    texel index `off` of tex_texels (int64, r | g << 21 | b << 42). Fixed point: the four texels
    are weighted with integer weights summing to 64 * 64, all three channels at once, so a lookup
    costs four loads and four multiplies."""
    # Wrap in floating point first (an integer modulo per pixel costs a slow division), then
    # shift by one texture width so the sub-texel position is positive and truncation floors.
    tu = tu - math.floor(tu)
    tv = 1.0 - tv
    tv = tv - math.floor(tv)
    xs = int((tu * w + (w - 0.5)) * _ONE)  # (x + w) in 1/64 texel, x = tu * w - 0.5 in [-0.5, w - 0.5)
    ys = int((tv * h + (h - 0.5)) * _ONE)
    x0 = (xs >> SUBTEXEL_BITS) - w  # in [-1, w - 1]
    y0 = (ys >> SUBTEXEL_BITS) - h
    ax = xs & (_ONE - 1)
    ay = ys & (_ONE - 1)
    if x0 < 0:
        x0 += w
    if y0 < 0:
        y0 += h
    x1 = x0 + 1
    if x1 >= w:
        x1 -= w
    y1 = y0 + 1
    if y1 >= h:
        y1 -= h
    row0 = off + y0 * w
    row1 = off + y1 * w
    acc = ((tex_texels[row0 + x0] * (_ONE - ax) + tex_texels[row0 + x1] * ax) * (_ONE - ay)
           + (tex_texels[row1 + x0] * (_ONE - ax) + tex_texels[row1 + x1] * ax) * ay)
    scale = 1.0 / (_ONE * _ONE)
    mask = (1 << TEXEL_LANE) - 1
    return ((acc & mask) * scale, ((acc >> TEXEL_LANE) & mask) * scale, ((acc >> (2 * TEXEL_LANE)) & mask) * scale)


@numba.njit(nogil=True, cache=True, inline="always")
def to_byte(value):
    """Round a colour channel in [0, 255] (clamped) to uint8."""
    value = value + 0.5
    if value > 255.0:
        value = 255.0
    if value < 0.0:
        value = 0.0
    return numba.uint8(value)
