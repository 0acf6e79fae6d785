"""Primary visibility by homogeneous rasterisation (z-buffer) for small meshes. Torch-free.

For the few thousand triangles of a procedural scene, testing every pixel of each triangle's
screen bounding box is cheaper than tracing one ray per pixel through a BVH (Embree's cost per
ray hardly falls with the triangle count, a rasteriser's falls with it). The result is the same
as the ray caster's: for each pixel, the nearest triangle hit by the ray through the pixel centre
(OpenCV convention, camera z = 1) and its z-depth, shaded as the ray caster shades a hit
(datagen.sim.shading), so neither the images nor the depth depend on the engine.

Shading is fused into the same kernel: every attribute the shading needs (1 / z, texture UV,
vertex colours) is a ratio of two affine functions of the pixel, with coefficients computed once
per triangle and frame, so a pixel costs a few multiply-adds and one texture lookup; no per-pixel
barycentrics, normals or ray directions are written out and read back.

Coverage is tested in 3D, without clipping or perspective division (Olano & Greer, homogeneous
rasterisation): with camera-frame vertices a, b, c and the pixel ray d, the ray meets the
triangle in front of the camera iff s * d.(a x b), s * d.(b x c), s * d.(c x a) are all >= 0,
s = sign(a.(b x c)). Each d.(p x q) is affine in the pixel (u, v), and its coefficients are exact
negatives for the two triangles sharing an edge, so shared edges leave no crack. The same three
values give the hit: z = a.(b x c) / (sum of the three), barycentric of c = d.(a x b) / sum, etc.
The screen bounding box comes from the triangle clipped to z >= NEAR (only for the box: a
triangle reaching behind the camera is still tested exactly).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .shading import mip_level_squared, sample_bilinear, to_byte

NEAR = 1e-6  # metres: the clipping plane of the bounding box only (not of the coverage test)


@numba.njit(nogil=True, cache=True, inline="always")
def _plane_coefficients(p, q, fx, fy, cx, cy, skew):
    """d.(p x q) = A u + B v + C for the pixel ray d = ((u - cx - skew y) / fx, y, 1), y = (v - cy) / fy."""
    w0 = p[1] * q[2] - p[2] * q[1]
    w1 = p[2] * q[0] - p[0] * q[2]
    w2 = p[0] * q[1] - p[1] * q[0]
    A = w0 / fx
    B = (w1 - w0 * skew / fx) / fy
    C = w2 - w0 * cx / fx - B * cy
    return A, B, C


@numba.njit(nogil=True, cache=True, inline="always")
def _edge_interval(a, r, lo, hi):
    """[lo, hi] narrowed to the u where a u + r >= 0 (empty: lo > hi)."""
    if a > 0.0:
        lo = max(lo, -r / a)
    elif a < 0.0:
        hi = min(hi, -r / a)
    elif r < 0.0:
        hi = lo - 1.0
    return lo, hi


@numba.njit(nogil=True, cache=True)
def _box(tri, fx, fy, cx, cy, skew, width, row0, row1, out):
    """Pixel bounding box [u0, u1] x [v0, v1] of the part of `tri` (3x3, camera frame) at
    z >= NEAR into out[0:4]; returns False when that part is empty or off the band."""
    poly = np.empty((4, 3))  # clipping a triangle at one plane gives at most 4 corners
    n = 0
    for k in range(3):
        p = tri[k]
        q = tri[(k + 1) % 3]
        if p[2] >= NEAR:
            poly[n] = p
            n += 1
        if (p[2] >= NEAR) != (q[2] >= NEAR):
            t = (NEAR - p[2]) / (q[2] - p[2])
            poly[n] = p + t * (q - p)
            n += 1
    if n == 0:
        return False
    umin = vmin = np.inf
    umax = vmax = -np.inf
    for k in range(n):
        x = poly[k, 0] / poly[k, 2]
        y = poly[k, 1] / poly[k, 2]
        u = fx * x + skew * y + cx
        v = fy * y + cy
        umin = min(umin, u)
        umax = max(umax, u)
        vmin = min(vmin, v)
        vmax = max(vmax, v)
    # pixel centres are integers; one pixel of slack covers the rounding of the projection
    u0 = max(0, int(np.floor(umin)) - 1)
    u1 = min(width - 1, int(np.ceil(umax)) + 1)
    v0 = max(row0, int(np.floor(vmin)) - 1)
    v1 = min(row1 - 1, int(np.ceil(vmax)) + 1)
    if u0 > u1 or v0 > v1:
        return False
    out[0], out[1], out[2], out[3] = u0, u1, v0, v1
    return True


# Per-face, per-frame coefficients of the shading pass: each is affine in the pixel (u, v), as
# A u + B v + C, and divided by the sum of the three edge functions gives the interpolated value.
COEF_SUM = 0  # e0 + e1 + e2 = det / z
COEF_U = 3  # texture u times the sum
COEF_V = 6  # texture v times the sum
COEF_RGB = 9  # vertex colour r, g, b times the sum (9 values)
COEF_DET = 18
COEF_NORMAL = 19  # unit geometric normal in the camera frame (for the mip level)
N_COEF = 22


@numba.njit(nogil=True, cache=True)
def render(vertices, faces, rot, origin, fx, fy, cx, cy, skew, width, row0, row1, pixel_angle,
           vertex_colors, face_colors, face_attr, material_kind, material_texture, material_factor,
           tex_texels, tex_offset, tex_width, tex_height, tex_levels,
           cam, coef, prim, inv_zbuf, rgb_out, depth_out):
    """RGB and z-depth of pixel rows [row0, row1) (pixel (u, v) at index (v - row0) * width + u
    of rgb_out (n, 3) uint8 and depth_out (n,) float32; misses black with depth 0): the nearest
    triangle of each pixel ray by a z-buffer (see the module docstring), then shaded as the ray
    caster shades a hit (datagen.sim.raycast._shade, datagen.sim.shading).

    vertices (V, 3) world frame; rot, origin: cam2world rotation and camera centre.
    Scratch buffers, reused between frames: cam (V, 3), coef (F, N_COEF) float64, prim (n,)
    int32, inv_zbuf (n,) float64."""
    n_pix = (row1 - row0) * width
    # 1 / z of the nearest hit so far (0 = none): the depth test needs no division per pixel
    for i in range(n_pix):
        inv_zbuf[i] = 0.0
        prim[i] = -1
    # camera-frame vertices: R^T (p - origin)
    for i in range(vertices.shape[0]):
        px = vertices[i, 0] - origin[0]
        py = vertices[i, 1] - origin[1]
        pz = vertices[i, 2] - origin[2]
        for k in range(3):
            cam[i, k] = rot[0, k] * px + rot[1, k] * py + rot[2, k] * pz
    tri = np.empty((3, 3))
    box = np.empty(4, np.int64)
    for f in range(faces.shape[0]):
        for k in range(3):
            tri[k] = cam[faces[f, k]]
        a, b, c = tri[0], tri[1], tri[2]
        det = a[0] * (b[1] * c[2] - b[2] * c[1]) + a[1] * (b[2] * c[0] - b[0] * c[2]) + a[2] * (b[0] * c[1] - b[1] * c[0])
        if det == 0.0:  # the triangle's plane passes through the camera centre: seen edge-on
            continue
        if not _box(tri, fx, fy, cx, cy, skew, width, row0, row1, box):
            continue
        A0, B0, C0 = _plane_coefficients(b, c, fx, fy, cx, cy, skew)  # weight of a (vertex 0)
        A1, B1, C1 = _plane_coefficients(c, a, fx, fy, cx, cy, skew)  # weight of b (vertex 1)
        A2, B2, C2 = _plane_coefficients(a, b, fx, fy, cx, cy, skew)  # weight of c (vertex 2)
        _face_coefficients(f, A0, B0, C0, A1, B1, C1, A2, B2, C2, det, a, b, c, faces, vertex_colors,
                           face_attr, material_kind, coef)
        s = 1.0 if det > 0.0 else -1.0
        inv_det = 1.0 / det
        for v in range(box[2], box[3] + 1):
            r0 = B0 * v + C0
            r1 = B1 * v + C1
            r2 = B2 * v + C2
            base = (v - row0) * width
            # the row's pixels inside all three edges: s (A u + r) >= 0 bounds u on one side
            # each; a pixel of slack either way, the exact test below decides
            lo, hi = float(box[0]), float(box[1])
            lo, hi = _edge_interval(s * A0, s * r0, lo, hi)
            lo, hi = _edge_interval(s * A1, s * r1, lo, hi)
            lo, hi = _edge_interval(s * A2, s * r2, lo, hi)
            if lo > hi:
                continue
            for u in range(max(box[0], int(np.floor(lo)) - 1), min(box[1], int(np.ceil(hi)) + 1) + 1):
                e0 = A0 * u + r0
                e1 = A1 * u + r1
                e2 = A2 * u + r2
                # inside and in front: 1 / z = (e0 + e1 + e2) / det > 0; nearer: larger 1 / z
                inv_z = (e0 + e1 + e2) * inv_det
                i = base + u
                hit = (s * e0 >= 0.0) & (s * e1 >= 0.0) & (s * e2 >= 0.0) & (inv_z > inv_zbuf[i])
                # selects instead of a branch: the row loop compiles to vector code
                inv_zbuf[i] = inv_z if hit else inv_zbuf[i]
                prim[i] = f if hit else prim[i]
    inv_fx = 1.0 / fx
    for v in range(row0, row1):
        y = (v - cy) / fy
        for u in range(width):
            i = (v - row0) * width + u
            f = prim[i]
            if f < 0:
                depth_out[i] = 0.0
                rgb_out[i, 0] = 0
                rgb_out[i, 1] = 0
                rgb_out[i, 2] = 0
                continue
            total = coef[f, 0] * u + (coef[f, 1] * v + coef[f, 2])
            inv_total = 1.0 / total
            z = coef[f, COEF_DET] * inv_total  # the ray's intersection with the triangle's plane
            depth_out[i] = z
            m = int(face_attr[f, 7])
            kind = material_kind[m]
            if kind == 1 or kind == 3:  # KIND_TEXTURE, KIND_TEXTURE_VERTEX_COLOR
                t = material_texture[m]
                lvl = 0
                if pixel_angle > 0.0:  # the footprint of datagen.sim.raycast._shade
                    # texels^2 = fp^2 / cos with cos = |n.d| / |d|, clamped at 0.05; compared
                    # squared again (texels^4) so that a pixel needs no division or square root
                    x = (u - cx - skew * y) * inv_fx
                    nd = coef[f, COEF_NORMAL] * x + coef[f, COEF_NORMAL + 1] * y + coef[f, COEF_NORMAL + 2]
                    dd = x * x + y * y + 1.0
                    fp = z * pixel_angle * face_attr[f, 6]
                    lvl = mip_level_squared(fp * fp * fp * fp * dd, max(nd * nd, 0.0025 * dd), tex_levels[t] - 1)
                tu = (coef[f, COEF_U] * u + (coef[f, COEF_U + 1] * v + coef[f, COEF_U + 2])) * inv_total
                tv = (coef[f, COEF_V] * u + (coef[f, COEF_V + 1] * v + coef[f, COEF_V + 2])) * inv_total
                r, g, b = sample_bilinear(tex_texels, tex_offset[t, lvl], tex_width[t, lvl], tex_height[t, lvl], tu, tv)
                r *= material_factor[m, 0]
                g *= material_factor[m, 1]
                b *= material_factor[m, 2]
                if kind == 3:  # times the interpolated vertex colour / 255
                    k = COEF_RGB
                    r *= (coef[f, k] * u + (coef[f, k + 1] * v + coef[f, k + 2])) * inv_total
                    g *= (coef[f, k + 3] * u + (coef[f, k + 4] * v + coef[f, k + 5])) * inv_total
                    b *= (coef[f, k + 6] * u + (coef[f, k + 7] * v + coef[f, k + 8])) * inv_total
                rgb_out[i, 0] = to_byte(r)
                rgb_out[i, 1] = to_byte(g)
                rgb_out[i, 2] = to_byte(b)
            elif kind == 2:  # KIND_VERTEX_COLOR (coefficients hold the colour itself)
                for c in range(3):
                    k = COEF_RGB + 3 * c
                    rgb_out[i, c] = to_byte((coef[f, k] * u + (coef[f, k + 1] * v + coef[f, k + 2])) * inv_total)
            else:
                rgb_out[i, 0] = face_colors[f, 0]
                rgb_out[i, 1] = face_colors[f, 1]
                rgb_out[i, 2] = face_colors[f, 2]


@numba.njit(nogil=True, cache=True, inline="always")
def _face_coefficients(f, A0, B0, C0, A1, B1, C1, A2, B2, C2, det, a, b, c, faces, vertex_colors,
                       face_attr, material_kind, coef):
    """coef[f] for the shading pass: an attribute with corner values x0, x1, x2 is
    (x0 e0 + x1 e1 + x2 e2) / (e0 + e1 + e2) at a pixel, its numerator affine like each e."""
    coef[f, 0] = A0 + A1 + A2
    coef[f, 1] = B0 + B1 + B2
    coef[f, 2] = C0 + C1 + C2
    coef[f, COEF_DET] = det
    kind = material_kind[int(face_attr[f, 7])]
    if kind == 1 or kind == 3:
        for j in range(2):  # u at face_attr[f, 0, 2, 4], v at [1, 3, 5]
            x0 = face_attr[f, j]
            x1 = face_attr[f, 2 + j]
            x2 = face_attr[f, 4 + j]
            k = COEF_U + 3 * j
            coef[f, k] = x0 * A0 + x1 * A1 + x2 * A2
            coef[f, k + 1] = x0 * B0 + x1 * B1 + x2 * B2
            coef[f, k + 2] = x0 * C0 + x1 * C1 + x2 * C2
        ux, uy, uz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        wx, wy, wz = c[0] - a[0], c[1] - a[1], c[2] - a[2]
        nx = uy * wz - uz * wy
        ny = uz * wx - ux * wz
        nz = ux * wy - uy * wx
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        inv = 1.0 / norm if norm > 0.0 else 0.0
        coef[f, COEF_NORMAL] = nx * inv
        coef[f, COEF_NORMAL + 1] = ny * inv
        coef[f, COEF_NORMAL + 2] = nz * inv
    if kind == 2 or kind == 3:
        scale = 1.0 if kind == 2 else 1.0 / 255.0  # a colour, or a multiplier of the texture
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        for ch in range(3):
            x0 = vertex_colors[i0, ch] * scale
            x1 = vertex_colors[i1, ch] * scale
            x2 = vertex_colors[i2, ch] * scale
            k = COEF_RGB + 3 * ch
            coef[f, k] = x0 * A0 + x1 * A1 + x2 * A2
            coef[f, k + 1] = x0 * B0 + x1 * B1 + x2 * B2
            coef[f, k + 2] = x0 * C0 + x1 * C1 + x2 * C2
