"""Primary visibility by homogeneous rasterisation (z-buffer), with the shading fused in. Used
for every mesh up to ~10^5 triangles and for larger ones at high resolution (datagen.sim.raycast.
auto_engine). Torch-free.

For the thousands of triangles of a procedural scene, testing the pixels of each triangle's
screen bounding box is cheaper than tracing one ray per pixel through a BVH (Embree's cost per
ray hardly falls with the triangle count, a rasteriser's falls with it). The result is the same
as the ray caster's: for each pixel, the nearest triangle hit by the ray through the pixel centre
(OpenCV convention, camera z = 1) and its z-depth, shaded as the ray caster shades a hit
(datagen.sim.shading), so neither the images nor the depth depend on the engine.

Shading is fused into the same kernel: every attribute the shading needs (1 / z, texture UV,
vertex colours) is a ratio of two affine functions of the pixel, with coefficients computed once
per visible triangle and frame, so a pixel costs a few multiply-adds and one texture lookup; no
per-pixel barycentrics, normals or ray directions are written out and read back.

Coverage is tested in 3D, without clipping or perspective division (Olano & Greer, homogeneous
rasterisation): with camera-frame vertices a, b, c and the pixel ray d, the ray meets the
triangle in front of the camera iff s * d.(a x b), s * d.(b x c), s * d.(c x a) are all >= 0,
s = sign(a.(b x c)). Each d.(p x q) is affine in the pixel (u, v), and its coefficients are exact
negatives for the two triangles sharing an edge, so shared edges leave no crack. The same three
values give the hit: z = a.(b x c) / (sum of the three), barycentric of c = d.(a x b) / sum, etc.
The screen bounding box comes from the triangle clipped to z >= NEAR (only for the box: a
triangle reaching behind the camera is still tested exactly).

Meshes of many triangles (lit procedural scenes are subdivided for their vertex lighting, scanned
scenes have ~10^6) need more, all exact:
- triangles are grouped into spatially compact clusters (`Clusters`: Morton order of the
  centroids, CLUSTER_SIZE each, with a bounding box and their own vertex list, a meshlet), and
  the mesh is stored in that order, so a frame reads it in sequential sweeps and moves each
  vertex into the camera frame once per cluster;
- a cluster whose box lies outside the band's view frustum is skipped whole (frustum culling:
  five planes per frame against the box's centre and half extent);
- the others are drawn nearest first, and one whose box is farther than everything already drawn
  under it is skipped whole (occlusion culling: the farthest depth of each TILE x TILE pixel tile,
  kept up to date lazily, against the nearest point of the box);
- a triangle whose pixel box holds at most SMALL_BOX pixel centres (most of a scanned mesh's) is
  tested at each of them, without the rows' edge intervals;
- the shading coefficients are computed only for the triangles that end up visible, when the
  shading pass first meets them, into a small direct-mapped cache.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .render_mesh import RenderMesh
from .shading import footprint_mip_level, sample_bilinear, to_byte

NEAR = 1e-6  # metres: the clipping plane of the bounding box only (not of the coverage test)
# pixels: how far outside a projected box or a row's edge interval a pixel centre may lie and
# still be tested exactly (the projection and the edge test round differently; both err by
# ~1e-12 px, and every pixel row tested costs time on meshes of small triangles)
SLACK = 1e-3


@numba.njit(nogil=True, cache=True, inline="always")
def _plane_coefficients(px, py, pz, qx, qy, qz, inv_fx, inv_fy, cx, cy, skew):
    """d.(p x q) = A u + B v + C for the pixel ray d = ((u - cx - skew y) / fx, y, 1), y = (v - cy) / fy
    (given 1 / fx and 1 / fy: no division per triangle)."""
    w0 = py * qz - pz * qy
    w1 = pz * qx - px * qz
    w2 = px * qy - py * qx
    A = w0 * inv_fx
    B = (w1 - w0 * skew * inv_fx) * inv_fy
    C = w2 - w0 * cx * inv_fx - B * cy
    return A, B, C


@numba.njit(nogil=True, cache=True, inline="always")
def _edge_interval(a, r, root, lo, hi):
    """[lo, hi] narrowed to the u where a u + r >= 0 (empty: lo > hi); root = -r / a."""
    if a > 0.0:
        lo = max(lo, root)
    elif a < 0.0:
        hi = min(hi, root)
    elif r < 0.0:
        hi = lo - 1.0
    return lo, hi


@numba.njit(nogil=True, cache=True)
def _box(tri, fx, fy, cx, cy, skew, width, row0, row1, poly, out):
    """Pixel bounding box [u0, u1] x [v0, v1] of the part of `tri` (3x3, camera frame) at
    z >= NEAR into out[0:4]; returns False when that part is empty or off the band.
    poly: (4, 3) scratch (clipping a triangle at one plane gives at most 4 corners)."""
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


CLUSTER_SIZE = 64  # triangles per culling cluster
# A triangle whose pixel box holds at most this many pixel centres is tested at every one of them
# instead of through the rows' edge intervals (see render). On the 1 M-triangle dense mesh of
# benchmarks/render.py (most boxes 1-9 pixels) 9 to 64 all beat the intervals, 16 best.
SMALL_BOX = 16


class Clusters:
    """A mesh's triangles in spatially compact groups for culling: `order` (F,) int32 face ids,
    cluster c holding order[start[c]:start[c + 1]], its world-frame bounding box bounds[c] =
    (xmin, ymin, zmin, xmax, ymax, zmax). Triangle j (of face order[j]) is what the rasteriser's
    buffers call j.

    Each cluster also has its own copy of its vertices (a meshlet): local_vertices[
    vertex_start[c]:vertex_start[c + 1]] (float32, world frame), and the triangle at order[j]
    has corners local_corners[j] (uint8) in that list, rows corner_vertices[j] of local_vertices
    (vertex_colors is indexed alike; face_colors, face_attr and face_normals by j). A frame then
    reads each cluster's data in one sequential sweep and moves each vertex into the camera frame
    once (a vertex of a mesh of small triangles is shared by about six), instead of three
    scattered reads through `faces` per triangle."""

    def __init__(self, mesh: RenderMesh, size: int = CLUSTER_SIZE):
        if 3 * size > 256:
            raise ValueError(f"cluster size {size}: local corner indices are uint8 (at most 85 triangles)")
        vertices, faces = mesh.vertices, mesh.faces
        tris = vertices[faces].astype(np.float64)  # (F, 3, 3)
        centre = tris.mean(axis=1)
        lo, hi = centre.min(axis=0), centre.max(axis=0)
        cells = np.clip(((centre - lo) / np.maximum(hi - lo, 1e-9) * 1023).astype(np.int64), 0, 1023)
        self.order = np.argsort(_morton3(cells), kind="stable").astype(np.int32)
        n = len(faces)
        self.start = np.append(np.arange(0, n, size), n).astype(np.int64)
        t = tris[self.order]
        self.bounds = np.concatenate([np.minimum.reduceat(t.min(axis=1), self.start[:-1]),
                                      np.maximum.reduceat(t.max(axis=1), self.start[:-1])], axis=1)
        # meshlets: the distinct vertices of each cluster, sorted by (cluster, vertex id)
        n_vertices = max(len(vertices), 1)
        cluster_of = np.repeat(np.arange(len(self.start) - 1, dtype=np.int64), np.diff(self.start))
        keys = cluster_of[:, None] * n_vertices + faces[self.order].astype(np.int64)
        unique, corner = np.unique(keys.ravel(), return_inverse=True)
        vertex_id = unique % n_vertices
        self.vertex_start = np.searchsorted(unique // n_vertices, np.arange(len(self.start))).astype(np.int64)
        self.local_vertices = np.ascontiguousarray(vertices[vertex_id], dtype=np.float32)
        self.corner_vertices = corner.reshape(-1, 3).astype(np.int32)  # rows of local_vertices
        self.local_corners = (self.corner_vertices - self.vertex_start[cluster_of][:, None]).astype(np.uint8)
        # what the shading reads, in the same order: a pixel's neighbours mostly hit triangles of
        # the same cluster, whose records then lie side by side in memory
        self.vertex_colors = np.ascontiguousarray(mesh.vertex_colors[vertex_id])
        self.face_colors = np.ascontiguousarray(mesh.face_colors[self.order])
        self.face_attr = np.ascontiguousarray(mesh.face_attr[self.order])
        # world-frame geometric normals, for the mip level (any length, as Embree's Ng)
        t32 = vertices[faces[self.order]]
        self.face_normals = np.cross(t32[:, 1] - t32[:, 0], t32[:, 2] - t32[:, 0]).astype(np.float32)


def _morton3(cells: np.ndarray) -> np.ndarray:
    """Interleave the bits of three 10-bit integer coordinates (Z-order)."""
    code = np.zeros(len(cells), np.int64)
    for bit in range(10):
        for axis in range(3):
            code |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code


@numba.njit(nogil=True, cache=True, inline="always")
def _camera_point(vertices, i, rot, origin):
    """R^T (vertices[i] - origin): a world point in the camera frame, as three scalars."""
    px = vertices[i, 0] - origin[0]
    py = vertices[i, 1] - origin[1]
    pz = vertices[i, 2] - origin[2]
    return (rot[0, 0] * px + rot[1, 0] * py + rot[2, 0] * pz,
            rot[0, 1] * px + rot[1, 1] * py + rot[2, 1] * pz,
            rot[0, 2] * px + rot[1, 2] * py + rot[2, 2] * pz)


@numba.njit(nogil=True, cache=True)
def frustum_planes(rot, origin, fx, fy, cx, cy, skew, width, row0, row1):
    """The band's view frustum as five world-frame half-spaces n . p + d >= 0 (rows of a (5, 4)
    array: nx, ny, nz, d): z >= NEAR and, for z > 0, u in [-1, width] and v in [row0 - 1, row1]
    written without the division (fx x + skew y + (cx + 1) z >= 0, ...), one pixel of slack like
    _box. A camera-frame normal n_c gives the world one R n_c, since (x, y, z) = R^T (p - origin)."""
    cam = np.array([[0.0, 0.0, 1.0], [fx, skew, cx + 1.0], [-fx, -skew, width - cx],
                    [0.0, fy, cy - row0 + 1.0], [0.0, -fy, row1 - cy]])
    planes = np.empty((5, 4))
    for k in range(5):
        for a in range(3):
            planes[k, a] = rot[a, 0] * cam[k, 0] + rot[a, 1] * cam[k, 1] + rot[a, 2] * cam[k, 2]
        planes[k, 3] = -(planes[k, 0] * origin[0] + planes[k, 1] * origin[1] + planes[k, 2] * origin[2])
    planes[0, 3] -= NEAR
    return planes


@numba.njit(nogil=True, cache=True, inline="always")
def _outside_frustum(bounds, c, planes):
    """True when the box bounds[c] lies wholly outside one of the half-spaces `planes`
    (frustum_planes): the box's largest n . p + d, at its centre plus |n| . half extent, is
    negative. The same test as every corner outside, at a quarter of the arithmetic."""
    mx = 0.5 * (bounds[c, 0] + bounds[c, 3])
    my = 0.5 * (bounds[c, 1] + bounds[c, 4])
    mz = 0.5 * (bounds[c, 2] + bounds[c, 5])
    hx = 0.5 * (bounds[c, 3] - bounds[c, 0])
    hy = 0.5 * (bounds[c, 4] - bounds[c, 1])
    hz = 0.5 * (bounds[c, 5] - bounds[c, 2])
    out = False
    for k in range(5):
        nx, ny, nz = planes[k, 0], planes[k, 1], planes[k, 2]
        reach = nx * mx + ny * my + nz * mz + planes[k, 3] + abs(nx) * hx + abs(ny) * hy + abs(nz) * hz
        out |= reach < 0.0
    return out


# Per-face shading coefficients (the cache's columns): each is affine in the pixel (u, v), as
# A u + B v + C, and divided by the sum of the three edge functions gives the interpolated value.
COEF_SUM = 0  # e0 + e1 + e2 = det / z
COEF_U = 3  # texture u times the sum
COEF_V = 6  # texture v times the sum
COEF_RGB = 9  # colour r, g, b times the sum (9 values): the vertex colour (material kind 2), or
# the multiplier of the texture: factor (kind 1), factor x vertex colour / 255 (kind 3)
COEF_DET = 18
COEF_NORMAL = 19  # unit geometric normal in the camera frame (for the mip level)
COEF_KIND = 22  # material kind, texture index, (pixel_angle x texels per metre)^4 for the mip level
COEF_TEX = 23
COEF_MIP = 24
N_COEF = 25
CACHE_SLOTS = 16384  # direct-mapped by triangle j (a power of two): every triangle of a procedural scene


TILE = 8  # pixels on a side of an occlusion tile
# A cluster is skipped as hidden only when every tile under it already holds a hit nearer than
# the cluster's nearest point by this relative margin (above the rounding of the computed 1 / z).
OCCLUSION_MARGIN = 1e-6


@numba.njit(nogil=True, cache=True)
def _cluster_rect(bounds, c, rot, origin, fx, fy, cx, cy, skew, width, row0, row1, rects, k_out):
    """The nearest camera z of box bounds[c] (at a corner: z is affine), and when that is
    >= NEAR the pixel rectangle rects[k_out] = (u0, u1, v0, v1) holding every pixel centre a
    point of the box can project to (the box of its eight projected corners, one pixel of slack,
    clipped to the band; empty when u0 > u1 or v0 > v1). Below NEAR, the whole band."""
    zmin = np.inf
    umin = vmin = np.inf
    umax = vmax = -np.inf
    for k in range(8):
        px = (bounds[c, 3] if k & 1 else bounds[c, 0]) - origin[0]
        py = (bounds[c, 4] if k & 2 else bounds[c, 1]) - origin[1]
        pz = (bounds[c, 5] if k & 4 else bounds[c, 2]) - origin[2]
        x = rot[0, 0] * px + rot[1, 0] * py + rot[2, 0] * pz
        y = rot[0, 1] * px + rot[1, 1] * py + rot[2, 1] * pz
        z = rot[0, 2] * px + rot[1, 2] * py + rot[2, 2] * pz
        zmin = min(zmin, z)
        if z >= NEAR:
            y /= z
            u = fx * x / z + skew * y + cx
            v = fy * y + cy
            umin = min(umin, u)
            umax = max(umax, u)
            vmin = min(vmin, v)
            vmax = max(vmax, v)
    if zmin < NEAR:
        rects[k_out, 0], rects[k_out, 1], rects[k_out, 2], rects[k_out, 3] = 0, width - 1, row0, row1 - 1
        return zmin
    rects[k_out, 0] = max(0, int(np.floor(umin)) - 1)
    rects[k_out, 1] = min(width - 1, int(np.ceil(umax)) + 1)
    rects[k_out, 2] = max(row0, int(np.floor(vmin)) - 1)
    rects[k_out, 3] = min(row1 - 1, int(np.ceil(vmax)) + 1)
    return zmin


@numba.njit(nogil=True, cache=True)
def _hidden(u0, u1, v0, v1, limit, inv_zbuf, tile_min, tile_dirty, n_tiles_u, width, row0, row1):
    """True when every pixel of [u0, u1] x [v0, v1] (band rows) already holds a hit with
    1 / z > limit: the tiles' minimum of inv_zbuf, recomputed for a tile drawn into since it was
    last read."""
    for ty in range((v0 - row0) // TILE, (v1 - row0) // TILE + 1):
        for tx in range(u0 // TILE, u1 // TILE + 1):
            t = ty * n_tiles_u + tx
            if tile_dirty[t]:
                least = np.inf
                for v in range(row0 + ty * TILE, min(row1, row0 + (ty + 1) * TILE)):
                    base = (v - row0) * width
                    for u in range(tx * TILE, min(width, (tx + 1) * TILE)):
                        least = min(least, inv_zbuf[base + u])
                tile_min[t] = least
                tile_dirty[t] = False
            if tile_min[t] <= limit:
                return False
    return True


@numba.njit(nogil=True, cache=True)
def render(cluster_start, cluster_bounds, vertex_start, local_vertices, local_corners, corner_vertices,
           vertex_colors, face_colors, face_attr, rot, origin, fx, fy, cx, cy, skew,
           width, row0, row1, pixel_angle, material_kind,
           material_texture, material_factor, tex_texels, tex_offset, tex_width, tex_height, tex_levels,
           face_normals, per_pixel, prim, inv_zbuf, bary1, bary2, cache_tag, cache_coef, rgb_out, depth_out):
    """RGB and z-depth of pixel rows [row0, row1) (pixel (u, v) at index (v - row0) * width + u
    of rgb_out (n, 3) uint8 and depth_out (n,) float32; misses black with depth 0): the nearest
    triangle of each pixel ray by a z-buffer (see the module docstring), then shaded as the ray
    caster shades a hit (datagen.sim.raycast._shade, datagen.sim.shading).

    rot, origin: cam2world rotation and camera centre; the mesh as `Clusters` holds it (world
    frame, triangles numbered j in cluster order; face_normals (F, 3) their world-frame normals).
    Scratch buffers, reused between frames: prim (n,) int32 (the nearest triangle j), inv_zbuf
    (n,) float64 (its 1 / z), and those of the shading (per_pixel: `_shade_barycentric`'s, else
    `_shade_coefficients`'). Returns the number of clusters drawn (not culled)."""
    n_pix = (row1 - row0) * width
    # 1 / z of the nearest hit so far (0 = none): the depth test needs no division per pixel
    for i in range(n_pix):
        inv_zbuf[i] = 0.0
        prim[i] = -1
    n_clusters = cluster_start.shape[0] - 1
    # the clusters in the band's frustum, nearest first: drawn in that order, a cluster behind
    # what is already drawn is found hidden by its box alone (occlusion culling)
    near_z = np.empty(n_clusters)
    visible = np.empty(n_clusters, np.int64)
    rects = np.empty((n_clusters, 4), np.int64)
    n_visible = 0
    planes = frustum_planes(rot, origin, fx, fy, cx, cy, skew, width, row0, row1)
    for c in range(n_clusters):
        if _outside_frustum(cluster_bounds, c, planes):
            continue
        near_z[n_visible] = _cluster_rect(cluster_bounds, c, rot, origin, fx, fy, cx, cy, skew, width, row0, row1,
                                          rects, n_visible)
        visible[n_visible] = c
        n_visible += 1
    n_tiles_u = (width + TILE - 1) // TILE
    n_tiles = n_tiles_u * ((row1 - row0 + TILE - 1) // TILE)
    tile_min = np.zeros(n_tiles)  # min of inv_zbuf over the tile's pixels, valid where not dirty
    tile_dirty = np.zeros(n_tiles, np.bool_)
    max_local = 0
    for c in range(n_clusters):
        max_local = max(max_local, vertex_start[c + 1] - vertex_start[c])
    cam = np.empty((max_local, 3))  # the cluster's vertices in the camera frame
    screen = np.empty((max_local, 2))  # and projected (for those at z >= NEAR)
    tri = np.empty((3, 3))
    poly = np.empty((4, 3))
    box = np.empty(4, np.int64)
    inv_fx = 1.0 / fx
    inv_fy = 1.0 / fy
    n_drawn = 0
    for k in np.argsort(near_z[:n_visible]):
        c = visible[k]
        ru0, ru1, rv0, rv1 = rects[k, 0], rects[k, 1], rects[k, 2], rects[k, 3]
        if ru0 > ru1 or rv0 > rv1:
            continue
        if near_z[k] >= NEAR and _hidden(ru0, ru1, rv0, rv1, (1.0 + OCCLUSION_MARGIN) / near_z[k], inv_zbuf,
                                         tile_min, tile_dirty, n_tiles_u, width, row0, row1):
            continue
        n_drawn += 1
        # the tiles under the cluster change
        for ty in range((rv0 - row0) // TILE, (rv1 - row0) // TILE + 1):
            for tx in range(ru0 // TILE, ru1 // TILE + 1):
                tile_dirty[ty * n_tiles_u + tx] = True
        l0 = vertex_start[c]
        for l in range(vertex_start[c + 1] - l0):
            x, y, z = _camera_point(local_vertices, l0 + l, rot, origin)
            cam[l, 0], cam[l, 1], cam[l, 2] = x, y, z
            if z >= NEAR:
                iz = 1.0 / z
                y *= iz
                screen[l, 0] = fx * x * iz + skew * y + cx
                screen[l, 1] = fy * y + cy
        for j in range(cluster_start[c], cluster_start[c + 1]):
            ia, ib, ic = local_corners[j, 0], local_corners[j, 1], local_corners[j, 2]
            az, bz, qz = cam[ia, 2], cam[ib, 2], cam[ic, 2]
            # wholly in front (most triangles): the box of the projected corners, and nothing more
            # read for the many tiny triangles with no pixel centre in it; _box (clipping at
            # z = NEAR) only for the rest
            if min(az, bz, qz) >= NEAR:
                umin = min(screen[ia, 0], screen[ib, 0], screen[ic, 0])
                umax = max(screen[ia, 0], screen[ib, 0], screen[ic, 0])
                vmin = min(screen[ia, 1], screen[ib, 1], screen[ic, 1])
                vmax = max(screen[ia, 1], screen[ib, 1], screen[ic, 1])
                # the pixel centres (integers) in the projected box, with SLACK for rounding
                bu0 = max(0, int(np.ceil(umin - SLACK)))
                bu1 = min(width - 1, int(np.floor(umax + SLACK)))
                bv0 = max(row0, int(np.ceil(vmin - SLACK)))
                bv1 = min(row1 - 1, int(np.floor(vmax + SLACK)))
                if bu0 > bu1 or bv0 > bv1:
                    continue
            else:
                for m in range(3):
                    tri[0, m] = cam[ia, m]
                    tri[1, m] = cam[ib, m]
                    tri[2, m] = cam[ic, m]
                if not _box(tri, fx, fy, cx, cy, skew, width, row0, row1, poly, box):
                    continue
                bu0, bu1, bv0, bv1 = box[0], box[1], box[2], box[3]
            ax, ay = cam[ia, 0], cam[ia, 1]
            bx, by = cam[ib, 0], cam[ib, 1]
            qx, qy = cam[ic, 0], cam[ic, 1]
            det = ax * (by * qz - bz * qy) + ay * (bz * qx - bx * qz) + az * (bx * qy - by * qx)
            if det == 0.0:  # the triangle's plane passes through the camera centre: seen edge-on
                continue
            A0, B0, C0 = _plane_coefficients(bx, by, bz, qx, qy, qz, inv_fx, inv_fy, cx, cy, skew)  # weight of a
            A1, B1, C1 = _plane_coefficients(qx, qy, qz, ax, ay, az, inv_fx, inv_fy, cx, cy, skew)  # weight of b
            A2, B2, C2 = _plane_coefficients(ax, ay, az, bx, by, bz, inv_fx, inv_fy, cx, cy, skew)  # weight of c
            # With the sign s of det folded in (exact: a negation), a pixel is covered iff all
            # three e >= 0, and 1 / z = (e0 + e1 + e2) / |det|.
            if det < 0.0:
                A0, B0, C0, A1, B1, C1, A2, B2, C2 = -A0, -B0, -C0, -A1, -B1, -C1, -A2, -B2, -C2
            inv_det = 1.0 / abs(det)
            # a small box: the exact test at each of its pixel centres, which costs less than the
            # edge intervals' three divisions and per-row work
            small = (bu1 - bu0 + 1) * (bv1 - bv0 + 1) <= SMALL_BOX
            # a row's pixels inside edge k: A u + r >= 0, i.e. u >= -r / A where A > 0, u <= -r / A
            # where A < 0, none where A = 0 and r < 0
            n0 = n1 = n2 = 0.0
            if not small:
                n0 = -1.0 / A0 if A0 != 0.0 else 0.0
                n1 = -1.0 / A1 if A1 != 0.0 else 0.0
                n2 = -1.0 / A2 if A2 != 0.0 else 0.0
            for v in range(bv0, bv1 + 1):
                r0 = B0 * v + C0
                r1 = B1 * v + C1
                r2 = B2 * v + C2
                u_first, u_last = bu0, bu1
                if not small:
                    lo, hi = float(bu0), float(bu1)
                    lo, hi = _edge_interval(A0, r0, r0 * n0, lo, hi)
                    lo, hi = _edge_interval(A1, r1, r1 * n1, lo, hi)
                    lo, hi = _edge_interval(A2, r2, r2 * n2, lo, hi)
                    if lo > hi:
                        continue
                    # pixel centres in [lo, hi] with SLACK; lo >= 0, so truncation rounds as
                    # ceil / floor would (a libm call each costs more than the rest of a short row)
                    x = lo - SLACK
                    u_first = int(x)
                    if u_first < x:
                        u_first += 1
                    u_last = min(bu1, int(hi + SLACK))
                base = (v - row0) * width
                # the exact test decides; selects instead of branches, so the row compiles to
                # vector code (two copies: with and without the barycentrics kept, written out: as
                # inline="always" helpers the dense mesh rendered 8-10 % slower in a same-process A/B)
                if per_pixel:
                    for u in range(u_first, u_last + 1):
                        e0 = A0 * u + r0
                        e1 = A1 * u + r1
                        e2 = A2 * u + r2
                        inv_z = (e0 + e1 + e2) * inv_det
                        i = base + u
                        hit = (e0 >= 0.0) & (e1 >= 0.0) & (e2 >= 0.0) & (inv_z > inv_zbuf[i])
                        inv_zbuf[i] = inv_z if hit else inv_zbuf[i]
                        prim[i] = j if hit else prim[i]
                        bary1[i] = e1 * inv_det if hit else bary1[i]
                        bary2[i] = e2 * inv_det if hit else bary2[i]
                    continue
                for u in range(u_first, u_last + 1):
                    e0 = A0 * u + r0
                    e1 = A1 * u + r1
                    e2 = A2 * u + r2
                    # inside and in front: 1 / z = (e0 + e1 + e2) / |det| > 0; nearer: larger 1 / z
                    inv_z = (e0 + e1 + e2) * inv_det
                    i = base + u
                    hit = (e0 >= 0.0) & (e1 >= 0.0) & (e2 >= 0.0) & (inv_z > inv_zbuf[i])
                    inv_zbuf[i] = inv_z if hit else inv_zbuf[i]
                    prim[i] = j if hit else prim[i]
    if per_pixel:
        _shade_barycentric(row0, row1, width, fx, fy, cx, cy, skew, rot, pixel_angle, corner_vertices,
                           vertex_colors, face_colors, face_attr, material_kind, material_texture, material_factor,
                           tex_texels, tex_offset, tex_width, tex_height, tex_levels, prim, rgb_out, depth_out,
                           face_normals, inv_zbuf, bary1, bary2)
    else:
        _shade_coefficients(row0, row1, width, fx, fy, cx, cy, skew, rot, origin, pixel_angle, local_vertices,
                            corner_vertices, vertex_colors, face_colors, face_attr, material_kind,
                            material_texture, material_factor, tex_texels, tex_offset, tex_width, tex_height,
                            tex_levels, prim, rgb_out, depth_out, cache_tag, cache_coef)
    return n_drawn


@numba.njit(nogil=True, cache=True)
def _shade_coefficients(row0, row1, width, fx, fy, cx, cy, skew, rot, origin, pixel_angle, local_vertices,
                        corner_vertices, vertex_colors, face_colors, face_attr, material_kind,
                        material_texture, material_factor, tex_texels, tex_offset, tex_width, tex_height,
                        tex_levels, prim, rgb_out, depth_out, cache_tag, cache_coef):
    """Shade rows [row0, row1) (see `render`) from the nearest triangle prim[i] of each pixel:
    its shading coefficients (the cache's columns above) computed once, when the pass first meets
    it, into cache_tag (CACHE_SLOTS,) int64 / cache_coef (CACHE_SLOTS, N_COEF) float64, then a
    few multiply-adds per pixel. Best where triangles cover many pixels."""
    inv_fx = 1.0 / fx
    for k in range(cache_tag.shape[0]):
        cache_tag[k] = -1
    slot_mask = cache_tag.shape[0] - 1  # a power of two
    for v in range(row0, row1):
        y = (v - cy) / fy
        prev = -1  # the face of the previous pixel: its coefficients stay in locals along a span
        s0 = s1 = s2 = det = u0 = u1 = u2 = w0 = w1 = w2 = 0.0
        l0 = l1 = l2 = l3 = l4 = l5 = l6 = l7 = l8 = n0 = n1 = n2 = mip = 0.0
        kind = t = top = 0
        for u in range(width):
            i = (v - row0) * width + u
            f = prim[i]
            if f < 0:
                depth_out[i] = 0.0
                rgb_out[i, 0] = 0
                rgb_out[i, 1] = 0
                rgb_out[i, 2] = 0
                continue
            if f != prev:
                slot = f & slot_mask
                if cache_tag[slot] != f:
                    _face_coefficients(f, local_vertices, corner_vertices, vertex_colors, face_attr, rot, origin,
                                       fx, fy, cx, cy, skew, pixel_angle, material_kind, material_texture,
                                       material_factor, cache_coef, slot)
                    cache_tag[slot] = f
                co = cache_coef  # read as co[slot, k]: no row view (see _face_coefficients)
                s0, s1, s2, det = co[slot, COEF_SUM], co[slot, COEF_SUM + 1], co[slot, COEF_SUM + 2], co[slot, COEF_DET]
                u0, u1, u2 = co[slot, COEF_U], co[slot, COEF_U + 1], co[slot, COEF_U + 2]
                w0, w1, w2 = co[slot, COEF_V], co[slot, COEF_V + 1], co[slot, COEF_V + 2]
                l0, l1, l2 = co[slot, COEF_RGB], co[slot, COEF_RGB + 1], co[slot, COEF_RGB + 2]
                l3, l4, l5 = co[slot, COEF_RGB + 3], co[slot, COEF_RGB + 4], co[slot, COEF_RGB + 5]
                l6, l7, l8 = co[slot, COEF_RGB + 6], co[slot, COEF_RGB + 7], co[slot, COEF_RGB + 8]
                n0, n1, n2 = co[slot, COEF_NORMAL], co[slot, COEF_NORMAL + 1], co[slot, COEF_NORMAL + 2]
                kind = int(co[slot, COEF_KIND])
                t = int(co[slot, COEF_TEX])
                top = tex_levels[t] - 1 if t >= 0 else 0
                mip = co[slot, COEF_MIP]
                prev = f
            inv_total = 1.0 / (s0 * u + (s1 * v + s2))
            z = det * inv_total  # the ray's intersection with the triangle's plane
            depth_out[i] = z
            if kind == 0:  # KIND_FACE_COLOR
                rgb_out[i, 0] = face_colors[f, 0]
                rgb_out[i, 1] = face_colors[f, 1]
                rgb_out[i, 2] = face_colors[f, 2]
                continue
            cr = (l0 * u + (l1 * v + l2)) * inv_total
            cg = (l3 * u + (l4 * v + l5)) * inv_total
            cb = (l6 * u + (l7 * v + l8)) * inv_total
            if kind == 2:  # KIND_VERTEX_COLOR: the interpolated colour itself
                rgb_out[i, 0] = to_byte(cr)
                rgb_out[i, 1] = to_byte(cg)
                rgb_out[i, 2] = to_byte(cb)
                continue
            # KIND_TEXTURE, KIND_TEXTURE_VERTEX_COLOR: the texture times (cr, cg, cb)
            lvl = 0
            if mip > 0.0:  # the footprint of datagen.sim.raycast._shade (n is a unit normal)
                x = (u - cx - skew * y) * inv_fx
                nd = n0 * x + n1 * y + n2
                dd = x * x + y * y + 1.0
                z2 = z * z
                lvl = footprint_mip_level(z2 * z2 * mip, dd, nd * nd, top)
            tu = (u0 * u + (u1 * v + u2)) * inv_total
            tv = (w0 * u + (w1 * v + w2)) * inv_total
            r, g, b = sample_bilinear(tex_texels, tex_offset[t, lvl], tex_width[t, lvl], tex_height[t, lvl], tu, tv)
            rgb_out[i, 0] = to_byte(r * cr)
            rgb_out[i, 1] = to_byte(g * cg)
            rgb_out[i, 2] = to_byte(b * cb)


@numba.njit(nogil=True, cache=True)
def _shade_barycentric(row0, row1, width, fx, fy, cx, cy, skew, rot, pixel_angle, corner_vertices, vertex_colors,
                       face_colors, face_attr, material_kind, material_texture, material_factor, tex_texels,
                       tex_offset, tex_width, tex_height, tex_levels, prim, rgb_out, depth_out, face_normals,
                       inv_zbuf, bary1, bary2):
    """Shade rows [row0, row1) (see `render`) from each pixel's barycentrics: bary1, bary2 (n,)
    float32, those of corners 1 and 2 times 1 / z, as the z-buffer pass left them for the nearest
    triangle prim[i] at 1 / z = inv_zbuf[i]; face_normals (F, 3) for the mip level. Best where
    most visible triangles cover a pixel or two (scanned meshes): shading coefficients would then
    cost more than they save."""
    # pixel i sees triangle j = prim[i] at z = 1 / inv_zbuf[i], with barycentrics
    # (e0, e1, e2) / (e0 + e1 + e2) = (1 - b1 - b2, b1, b2); what the triangle contributes is read
    # into locals when j changes along the row. Written out here rather than through a per-hit
    # helper shared with the ray caster: numba compiled that 2.7x slower.
    inv_fx = 1.0 / fx
    inv_fy = 1.0 / fy
    for v in range(row0, row1):
        y = (v - cy) * inv_fy
        prev = -1
        kind = t = top = 0
        fr = fg = fb = tu0 = tu1 = tu2 = tv0 = tv1 = tv2 = mip = nx = ny = nz = nn = 0.0
        c00 = c01 = c02 = c10 = c11 = c12 = c20 = c21 = c22 = 0.0
        for u in range(width):
            i = (v - row0) * width + u
            j = prim[i]
            if j < 0:
                depth_out[i] = 0.0
                rgb_out[i, 0] = 0
                rgb_out[i, 1] = 0
                rgb_out[i, 2] = 0
                continue
            if j != prev:
                prev = j
                m = int(face_attr[j, 7])
                kind = material_kind[m]
                if kind == 0:  # KIND_FACE_COLOR
                    fr, fg, fb = face_colors[j, 0], face_colors[j, 1], face_colors[j, 2]
                else:
                    # the multiplier: the material factor (texture), and / or the corner colours
                    fr, fg, fb = material_factor[m, 0], material_factor[m, 1], material_factor[m, 2]
                    if kind == 2:
                        fr = fg = fb = 1.0
                    if kind == 2 or kind == 3:
                        i0, i1, i2 = corner_vertices[j, 0], corner_vertices[j, 1], corner_vertices[j, 2]
                        scale = 1.0 if kind == 2 else 1.0 / 255.0
                        c00 = vertex_colors[i0, 0] * scale
                        c01 = vertex_colors[i0, 1] * scale
                        c02 = vertex_colors[i0, 2] * scale
                        c10 = vertex_colors[i1, 0] * scale
                        c11 = vertex_colors[i1, 1] * scale
                        c12 = vertex_colors[i1, 2] * scale
                        c20 = vertex_colors[i2, 0] * scale
                        c21 = vertex_colors[i2, 1] * scale
                        c22 = vertex_colors[i2, 2] * scale
                    if kind == 1 or kind == 3:  # KIND_TEXTURE, KIND_TEXTURE_VERTEX_COLOR
                        t = material_texture[m]
                        top = tex_levels[t] - 1
                        tu0, tv0 = face_attr[j, 0], face_attr[j, 1]
                        tu1, tv1 = face_attr[j, 2], face_attr[j, 3]
                        tu2, tv2 = face_attr[j, 4], face_attr[j, 5]
                        mip = pixel_angle * face_attr[j, 6]  # footprint in texels per metre of depth
                        nx, ny, nz = face_normals[j, 0], face_normals[j, 1], face_normals[j, 2]
                        nn = nx * nx + ny * ny + nz * nz
            z = 1.0 / inv_zbuf[i]
            depth_out[i] = z
            if kind == 0:
                rgb_out[i, 0] = fr
                rgb_out[i, 1] = fg
                rgb_out[i, 2] = fb
                continue
            b1 = bary1[i] * z
            b2 = bary2[i] * z
            b0 = 1.0 - b1 - b2
            r, g, b = fr, fg, fb
            if kind == 2 or kind == 3:
                r *= b0 * c00 + b1 * c10 + b2 * c20
                g *= b0 * c01 + b1 * c11 + b2 * c21
                b *= b0 * c02 + b1 * c12 + b2 * c22
            if kind == 1 or kind == 3:
                lvl = 0
                if pixel_angle > 0.0:  # as datagen.sim.raycast._shade, the ray (x, y, 1) in the world frame
                    x = (u - cx - skew * y) * inv_fx
                    dx = rot[0, 0] * x + rot[0, 1] * y + rot[0, 2]
                    dy = rot[1, 0] * x + rot[1, 1] * y + rot[1, 2]
                    dz = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2]
                    dn = dx * nx + dy * ny + dz * nz
                    dd_nn = (dx * dx + dy * dy + dz * dz) * nn
                    if dd_nn <= 0.0:  # degenerate triangle: no incidence angle, take a facing one
                        dn = dd_nn = 1.0
                    fp = z * mip
                    lvl = footprint_mip_level(fp * fp * fp * fp, dd_nn, dn * dn, top)
                tr, tg, tb = sample_bilinear(tex_texels, tex_offset[t, lvl], tex_width[t, lvl], tex_height[t, lvl],
                                             b0 * tu0 + b1 * tu1 + b2 * tu2, b0 * tv0 + b1 * tv1 + b2 * tv2)
                r *= tr
                g *= tg
                b *= tb
            rgb_out[i, 0] = to_byte(r)
            rgb_out[i, 1] = to_byte(g)
            rgb_out[i, 2] = to_byte(b)


@numba.njit(nogil=True, cache=True)
def _face_coefficients(f, vertices, faces, vertex_colors, face_attr, rot, origin, fx, fy, cx, cy, skew, pixel_angle,
                       material_kind, material_texture, material_factor, coef, slot):
    """coef[slot] (N_COEF values) of triangle f (corners faces[f] of vertices and vertex_colors)
    for the shading pass: an attribute with corner values x0, x1, x2 is
    (x0 e0 + x1 e1 + x2 e2) / (e0 + e1 + e2) at a pixel, its numerator affine like each e (the
    same e as the z-buffer pass computes). Scalars and 2-D indexing only: through row views of
    the arrays (the earlier form) a call measured about 1.5x slower."""
    ax, ay, az = _camera_point(vertices, faces[f, 0], rot, origin)
    bx, by, bz = _camera_point(vertices, faces[f, 1], rot, origin)
    qx, qy, qz = _camera_point(vertices, faces[f, 2], rot, origin)
    det = ax * (by * qz - bz * qy) + ay * (bz * qx - bx * qz) + az * (bx * qy - by * qx)
    inv_fx, inv_fy = 1.0 / fx, 1.0 / fy
    A0, B0, C0 = _plane_coefficients(bx, by, bz, qx, qy, qz, inv_fx, inv_fy, cx, cy, skew)
    A1, B1, C1 = _plane_coefficients(qx, qy, qz, ax, ay, az, inv_fx, inv_fy, cx, cy, skew)
    A2, B2, C2 = _plane_coefficients(ax, ay, az, bx, by, bz, inv_fx, inv_fy, cx, cy, skew)
    sa, sb, sc = A0 + A1 + A2, B0 + B1 + B2, C0 + C1 + C2
    coef[slot, COEF_SUM] = sa
    coef[slot, COEF_SUM + 1] = sb
    coef[slot, COEF_SUM + 2] = sc
    coef[slot, COEF_DET] = det
    m = int(face_attr[f, 7])
    kind = material_kind[m]
    coef[slot, COEF_KIND] = kind
    coef[slot, COEF_TEX] = material_texture[m] if (kind == 1 or kind == 3) else -1
    coef[slot, COEF_MIP] = 0.0
    if kind == 1 or kind == 3:
        for j in range(2):  # u at face_attr[f, 0, 2, 4], v at [1, 3, 5]
            x0 = face_attr[f, j]
            x1 = face_attr[f, 2 + j]
            x2 = face_attr[f, 4 + j]
            k = COEF_U + 3 * j
            coef[slot, k] = x0 * A0 + x1 * A1 + x2 * A2
            coef[slot, k + 1] = x0 * B0 + x1 * B1 + x2 * B2
            coef[slot, k + 2] = x0 * C0 + x1 * C1 + x2 * C2
        ux, uy, uz = bx - ax, by - ay, bz - az
        wx, wy, wz = qx - ax, qy - ay, qz - az
        nx = uy * wz - uz * wy
        ny = uz * wx - ux * wz
        nz = ux * wy - uy * wx
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        inv = 1.0 / norm if norm > 0.0 else 0.0
        coef[slot, COEF_NORMAL] = nx * inv
        coef[slot, COEF_NORMAL + 1] = ny * inv
        coef[slot, COEF_NORMAL + 2] = nz * inv
        texels_per_rad = pixel_angle * face_attr[f, 6]  # pixel footprint in texels per metre of depth
        t2 = texels_per_rad * texels_per_rad
        coef[slot, COEF_MIP] = t2 * t2 if pixel_angle > 0.0 else 0.0
    if kind == 1:  # constant multiplier: the factor at all three corners
        for ch in range(3):
            x = material_factor[m, ch]
            k = COEF_RGB + 3 * ch
            coef[slot, k] = x * sa
            coef[slot, k + 1] = x * sb
            coef[slot, k + 2] = x * sc
    elif kind == 2 or kind == 3:
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        for ch in range(3):
            # a colour (kind 2), or the multiplier of the texture, factor x colour / 255 (kind 3)
            scale = 1.0 if kind == 2 else material_factor[m, ch] / 255.0
            x0 = vertex_colors[i0, ch] * scale
            x1 = vertex_colors[i1, ch] * scale
            x2 = vertex_colors[i2, ch] * scale
            k = COEF_RGB + 3 * ch
            coef[slot, k] = x0 * A0 + x1 * A1 + x2 * A2
            coef[slot, k + 1] = x0 * B0 + x1 * B1 + x2 * B2
            coef[slot, k + 2] = x0 * C0 + x1 * C1 + x2 * C2
