"""CPU RGB + z-depth rendering by ray casting: Embree (embreex) finds the first hit of one ray
per pixel, a compiled numba kernel shades it. Torch-free.

Why this design (see reference/RENDERING.md, measured on the 2-core target machine):
- Rays are built in the camera frame with z = 1, so Embree's hit distance *is* the z-depth;
  no division, exact to float32 rounding. Pixel (u, v) is the ray through
  ((u - cx) / fx, (v - cy) / fy, 1): pixel centres at integer coordinates (OpenCV).
- `EmbreeScene.run(..., output=1)` returns primitive id, barycentrics and distance in one call
  and releases the GIL; texture lookup in numpy costs more than the casting, so the lookup is
  one fused nogil numba kernel.
- Ray directions are rotated inside a numba kernel rather than with a numpy matmul: a small
  BLAS call wakes OpenBLAS worker threads that then spin on the other core.
- Camera rays are coherent: on large meshes they are traced in 4x2-pixel packets through
  Embree 4's C API (datagen.sim.embree4, ~1.5x faster than single rays); embreex's single-ray
  `run` is the fallback. Most frames are rasterised instead (datagen.sim.raster: the same rays
  and depths from a z-buffer with frustum and occlusion culling and the shading fused in):
  procedural scenes always, large meshes at high resolution (`auto_engine`).
- Threads split the image into row bands (both Embree and the kernels drop the GIL). For the
  highest throughput run one single-threaded renderer per process instead.
"""
from __future__ import annotations

import logging
import threading
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

from . import embree4, raster
from .camera import check_intrinsics, check_pose
from .render_mesh import KIND_TEXTURE, KIND_TEXTURE_VERTEX_COLOR, KIND_VERTEX_COLOR, RenderMesh
from .shading import footprint_mip_level, sample_bilinear, to_byte

log = logging.getLogger(__name__)


@numba.njit(nogil=True, cache=True)
def _camera_rays(fx, fy, cx, cy, skew, width, row0, row1, rot, dirs_out):
    """World-frame directions for pixel rows [row0, row1): R @ (x, y, 1), camera z = 1."""
    k = 0
    for v in range(row0, row1):
        y = (v - cy) / fy
        for u in range(width):
            x = (u - cx - skew * y) / fx
            dirs_out[k, 0] = rot[0, 0] * x + rot[0, 1] * y + rot[0, 2]
            dirs_out[k, 1] = rot[1, 0] * x + rot[1, 1] * y + rot[1, 2]
            dirs_out[k, 2] = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2]
            k += 1


@numba.njit(nogil=True, cache=True)
def _shade(prim, bu, bv, tfar, dirs, normals, pixel_angle, faces, vertex_colors, face_colors,
           face_attr, material_kind, material_texture, material_factor,
           tex_texels, tex_offset, tex_width, tex_height, tex_levels, rgb_out, depth_out):
    """Colour and z-depth of each ray's hit; misses get depth 0 and black.

    Embree's barycentrics: hit = (1 - u - v) * p0 + u * p1 + v * p2.
    Mip level: the pixel covers about z * pixel_angle metres of a fronto-parallel plane at depth z
    (exact for any pixel of a pinhole), divided by sqrt(cos) of the incidence angle as an
    isotropic compromise for tilted surfaces; then the nearest level (datagen.sim.shading;
    pixel_angle <= 0 disables mipmapping).
    """
    n = prim.shape[0]
    for i in range(n):
        f = prim[i]
        if f < 0:
            depth_out[i] = 0.0
            rgb_out[i, 0] = 0
            rgb_out[i, 1] = 0
            rgb_out[i, 2] = 0
            continue
        depth_out[i] = tfar[i]
        b1 = bu[i]
        b2 = bv[i]
        b0 = 1.0 - b1 - b2
        m = int(face_attr[f, 7])
        kind = material_kind[m]
        if kind == 1 or kind == 3:  # KIND_TEXTURE, KIND_TEXTURE_VERTEX_COLOR
            t = material_texture[m]
            lvl = 0
            if pixel_angle > 0.0:
                dx = dirs[i, 0]
                dy = dirs[i, 1]
                dz = dirs[i, 2]
                nx = normals[i, 0]
                ny = normals[i, 1]
                nz = normals[i, 2]
                dn = dx * nx + dy * ny + dz * nz
                dd_nn = (dx * dx + dy * dy + dz * dz) * (nx * nx + ny * ny + nz * nz)
                if dd_nn <= 0.0:  # degenerate triangle: no incidence angle, take a facing one
                    dn = dd_nn = 1.0
                fp = tfar[i] * pixel_angle * face_attr[f, 6]
                lvl = footprint_mip_level(fp * fp * fp * fp, dd_nn, dn * dn, tex_levels[t] - 1)
            tu = b0 * face_attr[f, 0] + b1 * face_attr[f, 2] + b2 * face_attr[f, 4]
            tv = b0 * face_attr[f, 1] + b1 * face_attr[f, 3] + b2 * face_attr[f, 5]
            r, g, b = sample_bilinear(tex_texels, tex_offset[t, lvl], tex_width[t, lvl], tex_height[t, lvl], tu, tv)
            r *= material_factor[m, 0]
            g *= material_factor[m, 1]
            b *= material_factor[m, 2]
            if kind == 3:  # baked light: times the interpolated vertex colour / 255
                i0 = faces[f, 0]
                i1 = faces[f, 1]
                i2 = faces[f, 2]
                r *= (b0 * vertex_colors[i0, 0] + b1 * vertex_colors[i1, 0] + b2 * vertex_colors[i2, 0]) * (1.0 / 255.0)
                g *= (b0 * vertex_colors[i0, 1] + b1 * vertex_colors[i1, 1] + b2 * vertex_colors[i2, 1]) * (1.0 / 255.0)
                b *= (b0 * vertex_colors[i0, 2] + b1 * vertex_colors[i1, 2] + b2 * vertex_colors[i2, 2]) * (1.0 / 255.0)
            rgb_out[i, 0] = to_byte(r)
            rgb_out[i, 1] = to_byte(g)
            rgb_out[i, 2] = to_byte(b)
        elif kind == 2:  # KIND_VERTEX_COLOR
            i0 = faces[f, 0]
            i1 = faces[f, 1]
            i2 = faces[f, 2]
            for c in range(3):
                rgb_out[i, c] = to_byte(b0 * vertex_colors[i0, c] + b1 * vertex_colors[i1, c] + b2 * vertex_colors[i2, c])
        else:
            rgb_out[i, 0] = face_colors[f, 0]
            rgb_out[i, 1] = face_colors[f, 1]
            rgb_out[i, 2] = face_colors[f, 2]


assert (KIND_TEXTURE, KIND_VERTEX_COLOR, KIND_TEXTURE_VERTEX_COLOR) == (1, 2, 3)  # the kernels' literal branches

# Which engine "auto" picks. A rasteriser's cost grows with the triangles it draws (datagen.sim.raster
# culls the clusters outside the view frustum and those hidden behind nearer ones) plus a little
# per pixel; a ray caster's with the pixel count times a BVH traversal that hardly shrinks with
# the mesh. So the rasteriser wins on small meshes at any resolution and on large meshes at high
# resolution. benchmarks/render_engines.py (one core, this machine; its committed results): on the
# 1 M-triangle dense mesh the packets take ~0.19-0.23 us per pixel, the rasteriser ~6.7 ms (6.7 ns
# per triangle of the mesh) + 0.056 us per pixel (9.5 vs 11.7 ms at 224x224, i.e. 20 triangles
# per pixel; 18.1 vs 37.9 ms at 518x392), so they cross at about 20-26 triangles per pixel; on
# procedural scenes (<= 12 k triangles) the rasteriser is 2.6-3.1x the faster.
RASTER_MAX_FACES = 100_000  # rasterise meshes up to this many triangles at any resolution (larger
# ones are shaded from per-pixel barycentrics: datagen.sim.raster.render's per_pixel)
RASTER_FACES_PER_PIXEL = 22  # and larger ones up to this many triangles per pixel of the frame


def auto_engine(num_faces: int, pixels: int) -> str:
    """The engine "auto" uses for a mesh of num_faces triangles rendered at `pixels` per frame."""
    if num_faces <= max(RASTER_MAX_FACES, RASTER_FACES_PER_PIXEL * pixels):
        return "raster"
    return "packets" if embree4.available() else "embreex"


class RayCaster:
    """Renders a RenderMesh: `rgb, depth = caster.render(K, width, height, cam2world)`.

    threads: row bands rendered in parallel (1 = the calling thread only).
    mipmaps: pick the texture level from the pixel footprint (False: always full resolution).
    engine: "raster" (z-buffer rasterisation of the same rays, datagen.sim.raster), "packets"
    (Embree 4 ray packets), "embreex" (single rays) or "auto" (`auto_engine`, chosen for each
    frame from its resolution; each engine's structure is built when a frame first needs it).
    `engine` then names the engine of the last frame.
    """

    def __init__(self, mesh: RenderMesh, threads: int = 1, mipmaps: bool = True, engine: str = "auto"):
        if engine not in ("auto", "raster", "packets", "embreex"):
            raise ValueError(f"unknown ray engine '{engine}'; choose auto, raster, packets or embreex")
        self.mesh = mesh
        self.requested_engine = engine
        self.engine = None if engine == "auto" else engine
        self.threads = max(1, int(threads))
        self.mipmaps = bool(mipmaps)
        self._scene = self._geometry = self._packets = self._clusters = None
        self._built: set[str] = set()
        if self.engine is not None:
            self._build(self.engine)
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self._buffers: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._lock = threading.Lock()
        self._committed = False
        self.clusters_drawn = 0  # raster engine: clusters not culled in the last frame (a diagnostic)

    def _build(self, engine: str) -> None:
        """The acceleration structure of `engine` for self.mesh (once)."""
        if engine in self._built:
            return
        mesh = self.mesh
        if engine == "raster":
            self._clusters = raster.Clusters(mesh)
        elif engine == "packets":
            self._packets = embree4.PacketScene(mesh.vertices, mesh.faces)
        elif engine == "embreex":
            from embreex import mesh_construction, rtcore_scene

            # robust=False: about 5-10 % faster; primary rays from inside a room rarely graze
            # edges (the conformance tests check surface accuracy).
            self._scene = rtcore_scene.EmbreeScene()
            self._geometry = mesh_construction.TriangleMesh(self._scene, mesh.vertices, mesh.faces)
        self._built.add(engine)
        if engine != "raster":
            self._committed = False  # Embree builds its BVH on the first query (see render)

    def _band_buffers(self, band: int, rows: int, width: int) -> dict:
        key = (band, rows, width)
        buf = self._buffers.get(key)
        if buf is None:
            n = rows * width
            buf = {"origins": np.empty((n, 3), np.float32), "dirs": np.empty((n, 3), np.float32),
                   "primID": np.empty(n, np.int32), "u": np.empty(n, np.float32), "v": np.empty(n, np.float32),
                   "tfar": np.empty(n, np.float32), "Ng": np.empty((n, 3), np.float32)}
            self._buffers[key] = buf
        return buf

    def _render_band(self, engine, band, row0, row1, width, K, cam2world, rgb, depth):
        """Render rows [row0, row1) into rgb, depth with `engine`; the raster engine returns the
        clusters it drew."""
        buf = self._band_buffers(band, row1 - row0, width)
        dirs = buf["dirs"]
        m = self.mesh
        pixel_angle = 1.0 / np.sqrt(K[0, 0] * K[1, 1]) if self.mipmaps else 0.0
        if engine == "raster":
            if "inv_zbuf" not in buf:
                buf["inv_zbuf"] = np.empty(buf["tfar"].shape[0])
                buf["cache_tag"] = np.empty(raster.CACHE_SLOTS, np.int64)
                buf["cache_coef"] = np.empty((raster.CACHE_SLOTS, raster.N_COEF))
            # large (scanned) meshes: triangles of a pixel or two, shaded from barycentrics
            per_pixel = m.num_faces > RASTER_MAX_FACES
            cl = self._clusters
            return raster.render(cl.start, cl.bounds, cl.vertex_start, cl.local_vertices, cl.local_corners,
                                 cl.corner_vertices, cl.vertex_colors, cl.face_colors, cl.face_attr,
                                 np.ascontiguousarray(cam2world[:3, :3]), np.ascontiguousarray(cam2world[:3, 3]),
                                 K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1], width, row0, row1, pixel_angle,
                                 m.material_kind, m.material_texture, m.material_factor, m.tex_texels, m.tex_offset,
                                 m.tex_width, m.tex_height, m.tex_levels, cl.face_normals, per_pixel,
                                 buf["primID"], buf["inv_zbuf"], buf["u"], buf["v"], buf["cache_tag"],
                                 buf["cache_coef"], rgb[row0 * width:row1 * width], depth[row0 * width:row1 * width])
        if engine == "packets":
            embree4.trace_camera(self._packets, K, width, row0, row1, cam2world[:3, :3], cam2world[:3, 3], buf)
            hit = buf
        else:
            origins = buf["origins"]
            origins[:] = cam2world[:3, 3].astype(np.float32)
            _camera_rays(K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1], width, row0, row1,
                         np.ascontiguousarray(cam2world[:3, :3]), dirs)
            hit = self._scene.run(origins, dirs, output=1)
        _shade(hit["primID"], hit["u"], hit["v"], hit["tfar"], dirs, hit["Ng"], pixel_angle, m.faces,
               m.vertex_colors, m.face_colors, m.face_attr, m.material_kind, m.material_texture,
               m.material_factor, m.tex_texels, m.tex_offset, m.tex_width, m.tex_height, m.tex_levels,
               rgb[row0 * width:row1 * width], depth[row0 * width:row1 * width])

    def render(self, K: np.ndarray, width: int, height: int, cam2world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RGB uint8 (H, W, 3) and z-depth float32 (H, W) in metres (0 = no hit).
        K: 3x3 pinhole (any principal point, optional skew); cam2world: 4x4 OpenCV axes."""
        K = check_intrinsics(K, width, height)
        cam2world = check_pose(cam2world)
        width, height = int(width), int(height)
        rgb = np.empty((height * width, 3), np.uint8)
        depth = np.empty(height * width, np.float32)
        with self._lock:  # the ray buffers are reused between calls
            engine = self.requested_engine
            if engine == "auto":
                engine = auto_engine(self.mesh.num_faces, width * height)
                if engine != self.engine:
                    log.debug("%d triangles at %dx%d: %s engine", self.mesh.num_faces, width, height, engine)
            self.engine = engine
            self._build(engine)
            if not self._committed and engine != "raster":
                # Embree builds its BVH on the first query; do it once, on one thread.
                self._render_band(engine, 0, 0, 1, width, K, cam2world, rgb, depth)
                self._committed = True
            n_bands = min(self.threads, height)
            edges = np.linspace(0, height, n_bands + 1).astype(int)
            if self._pool is None or n_bands == 1:
                drawn = [self._render_band(engine, 0, 0, height, width, K, cam2world, rgb, depth)]
            else:
                futures = [self._pool.submit(self._render_band, engine, b, edges[b], edges[b + 1], width, K,
                                             cam2world, rgb, depth) for b in range(n_bands)]
                drawn = [fut.result() for fut in futures]
            if engine == "raster":  # what the culling left to draw (per band, summed)
                self.clusters_drawn = int(sum(drawn))
        return rgb.reshape(height, width, 3), depth.reshape(height, width)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._buffers.clear()
        if self._packets is not None:
            self._packets.close()
            self._packets = None
        self._scene = None
        self._geometry = None
        self._clusters = None
        self._built.clear()
