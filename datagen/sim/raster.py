"""Primary visibility by homogeneous rasterisation (z-buffer) for small meshes. Torch-free.

For the few thousand triangles of a procedural scene, testing every pixel of each triangle's
screen bounding box is cheaper than tracing one ray per pixel through a BVH (Embree's cost per
ray hardly falls with the triangle count, a rasteriser's falls with it). The result is the same
as the ray caster's: for each pixel, the nearest triangle hit by the ray through the pixel centre
(OpenCV convention, camera z = 1), its z-depth and Embree-style barycentrics (hit = (1 - u - v)
p0 + u p1 + v p2), so the shading kernel and the depth are unchanged.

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

import numba
import numpy as np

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
    poly = np.empty((9, 3))  # clipping a triangle at one plane gives at most 4 corners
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


@numba.njit(nogil=True, cache=True)
def rasterize(vertices, faces, rot, origin, fx, fy, cx, cy, skew, width, row0, row1,
              prim, bu, bv, tfar, normals, dirs):
    """Nearest hit of each pixel ray of rows [row0, row1) (see the module docstring) into the
    band's arrays (pixel (u, v) at index (v - row0) * width + u): prim (-1 on a miss), Embree
    barycentrics bu, bv, z-depth tfar (0 on a miss), and camera-frame geometric normal and ray
    direction (the shading kernel uses only the angle between them).

    vertices (V, 3) world frame; rot, origin: cam2world rotation and camera centre."""
    n_pix = (row1 - row0) * width
    # 1 / z of the nearest hit so far (0 = none): the depth test needs no division per pixel
    inv_zbuf = np.zeros(n_pix)
    for i in range(n_pix):
        prim[i] = -1
    # camera-frame vertices: R^T (p - origin)
    cam = np.empty((vertices.shape[0], 3))
    for i in range(vertices.shape[0]):
        px = vertices[i, 0] - origin[0]
        py = vertices[i, 1] - origin[1]
        pz = vertices[i, 2] - origin[2]
        for k in range(3):
            cam[i, k] = rot[0, k] * px + rot[1, k] * py + rot[2, k] * pz
    tri = np.empty((3, 3))
    box = np.empty(4, np.int64)
    coef = np.empty((faces.shape[0], 10))  # (A, B, C) of the edges bc, ca, ab, then det
    for f in range(faces.shape[0]):
        for k in range(3):
            tri[k] = cam[faces[f, k]]
        a, b, c = tri[0], tri[1], tri[2]
        det = a[0] * (b[1] * c[2] - b[2] * c[1]) + a[1] * (b[2] * c[0] - b[0] * c[2]) + a[2] * (b[0] * c[1] - b[1] * c[0])
        coef[f, 9] = det
        if det == 0.0:  # the triangle's plane passes through the camera centre: seen edge-on
            continue
        A0, B0, C0 = _plane_coefficients(b, c, fx, fy, cx, cy, skew)  # weight of a (vertex 0)
        A1, B1, C1 = _plane_coefficients(c, a, fx, fy, cx, cy, skew)  # weight of b (vertex 1)
        A2, B2, C2 = _plane_coefficients(a, b, fx, fy, cx, cy, skew)  # weight of c (vertex 2)
        coef[f, 0], coef[f, 1], coef[f, 2] = A0, B0, C0
        coef[f, 3], coef[f, 4], coef[f, 5] = A1, B1, C1
        coef[f, 6], coef[f, 7], coef[f, 8] = A2, B2, C2
        if not _box(tri, fx, fy, cx, cy, skew, width, row0, row1, box):
            continue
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
    for v in range(row0, row1):
        y = (v - cy) / fy
        for u in range(width):
            i = (v - row0) * width + u
            x = (u - cx - skew * y) / fx
            dirs[i, 0] = x
            dirs[i, 1] = y
            dirs[i, 2] = 1.0
            f = prim[i]
            if f < 0:
                tfar[i] = 0.0
                continue
            e0 = coef[f, 0] * u + (coef[f, 1] * v + coef[f, 2])
            e1 = coef[f, 3] * u + (coef[f, 4] * v + coef[f, 5])
            e2 = coef[f, 6] * u + (coef[f, 7] * v + coef[f, 8])
            total = e0 + e1 + e2
            tfar[i] = coef[f, 9] / total  # z = det / (e0 + e1 + e2), as the ray's plane intersection
            bu[i] = e1 / total
            bv[i] = e2 / total
            p0 = cam[faces[f, 0]]
            p1 = cam[faces[f, 1]]
            p2 = cam[faces[f, 2]]
            ux, uy, uz = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
            wx, wy, wz = p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]
            normals[i, 0] = uy * wz - uz * wy
            normals[i, 1] = uz * wx - ux * wz
            normals[i, 2] = ux * wy - uy * wx
