"""Lighting baked into procedural scenes at generation time, as a per-vertex multiplier of the
texture (glTF COLOR_0 on a textured primitive: rendered colour = texture x colour / 255).

For every vertex (a point on a surface with its normal) `bake_vertex_light` computes, in linear
units where 1.0 is "fully lit":
  ambient(n) x AO         ambient light, stronger on surfaces facing `ambient_direction` (the
                          side daylight comes from: A x (1 + directionality x n . d), so two
                          walls meeting in a corner differ, as in a real room), times
                          ambient occlusion over `ao_samples` cosine-weighted hemisphere rays
                          (a fixed Fibonacci pattern, the same for every vertex: no per-vertex
                          noise), a hit at distance t < ao_distance_m occluding 1 - t / that;
+ sum over area lights    Lambert: intensity x cos(vertex normal) x cos(light normal) / d^2 for
                          a 3 x 3 (shadow_grid^2) stratified grid of samples over the light's
                          rectangle, each with a shadow ray (soft shadows); the light colour is
                          slightly warm, the ambient slightly cool.
`tone_map` turns that into uint8 RGBA with 1 - exp(-exposure x): typical lit walls land at
about 0.8-0.9 of the texture's brightness, floors under a lamp saturate at 1.0, corners and the
space under furniture are darker. A vertex colour cannot brighten a texture (255 = texture as
it is), so the exposure sets how much darker than the unlit scenes the frames get.

`grid_lines` says where a surface needs vertices for this light to show: close together near a
rectangle's edges (AO in corners and at the floor line), coarse in the middle.

Rays are traced with Embree (embreex, occlusion queries); the scene is the merged triangles of
all objects in the world frame (glTF Y-up, metres). Deterministic: the sample patterns are fixed
and nothing is random. Torch-free; imports numpy and embreex.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SURFACE_OFFSET_M = 2e-3  # ray origins start this far off the surface (no self-hits)


@dataclass(frozen=True)
class AreaLight:
    """A rectangle emitting towards `normal` (unit): centre, the two half-edge vectors (in its
    plane, orthogonal to each other and to `normal`) and the linear RGB intensity."""
    centre: tuple
    half_u: tuple
    half_v: tuple
    normal: tuple
    intensity: tuple

    @property
    def area(self) -> float:
        return 4.0 * float(np.linalg.norm(self.half_u) * np.linalg.norm(self.half_v))


@dataclass(frozen=True)
class LightingParams:
    """Everything the bake depends on (all in metres / linear units)."""
    ambient: float = 0.8  # ambient term at AO = 1 (before tone mapping): light bounced off the room
    ambient_rgb: tuple = (0.97, 0.99, 1.0)  # slightly cool (sky/bounce light)
    ambient_directionality: float = 0.4  # ambient x (1 + this x n . ambient_direction)
    ao_samples: int = 64
    ao_distance_m: float = 1.0
    light_intensity: float = 6.0  # per ceiling light: irradiance x d^2 on its axis
    light_rgb: tuple = (1.0, 0.92, 0.8)  # warm white (about 3500 K)
    light_size_m: float = 0.6  # side of the square ceiling light
    light_below_ceiling_m: float = 0.02
    light_spacing_m: float = 3.5  # one light per this much of a room's long side (at least one)
    max_lights_per_room: int = 4
    shadow_grid: int = 3  # shadow_grid x shadow_grid samples over each light
    max_light_distance_m: float = 10.0
    exposure: float = 2.2  # tone map 1 - exp(-exposure x)


# ---------------------------------------------------------------- where vertices go
def grid_lines(lo: float, hi: float, edge_steps=(0.1, 0.3), max_step: float = 0.7, cuts=()) -> np.ndarray:
    """Sorted coordinates of grid lines over [lo, hi]: both ends, lines `edge_steps` in from each
    end (where they fit, at least 5 cm from the middle), the `cuts` inside (lo, hi), and the
    remaining gaps split evenly so none is longer than `max_step`."""
    lo, hi = float(lo), float(hi)
    length = hi - lo
    pts = {lo, hi}
    for e in edge_steps:
        if e < length / 2 - 0.05:
            pts.add(lo + e)
            pts.add(hi - e)
    for c in cuts:
        if lo + 1e-6 < c < hi - 1e-6:
            pts.add(float(c))
    base = np.array(sorted(pts))
    out = [base[0]]
    for a, b in zip(base[:-1], base[1:]):
        if b - a < 1e-6:
            continue
        n = max(1, int(math.ceil((b - a) / max_step - 1e-9)))
        out.extend(a + (b - a) * np.arange(1, n) / n)
        out.append(b)
    out[-1] = hi
    return np.asarray(out, float)


# ---------------------------------------------------------------- lights of a room
def ceiling_lights(rect, y_ceiling: float, params: LightingParams = LightingParams()) -> list[AreaLight]:
    """Square ceiling lights along the long axis of the room interior `rect` (x0, z0, x1, z1),
    `params.light_below_ceiling_m` under the ceiling at `y_ceiling`, facing down."""
    x0, z0, x1, z1 = (float(v) for v in rect)
    along_x = (x1 - x0) >= (z1 - z0)
    long_side = max(x1 - x0, z1 - z0)
    n = int(np.clip(round(long_side / params.light_spacing_m), 1, params.max_lights_per_room))
    h = params.light_size_m / 2
    y = y_ceiling - params.light_below_ceiling_m
    rgb = tuple(params.light_intensity * c for c in params.light_rgb)
    out = []
    for i in range(n):
        t = (i + 0.5) / n
        cx = x0 + t * (x1 - x0) if along_x else (x0 + x1) / 2
        cz = (z0 + z1) / 2 if along_x else z0 + t * (z1 - z0)
        out.append(AreaLight((cx, y, cz), (h, 0.0, 0.0), (0.0, 0.0, h), (0.0, -1.0, 0.0), rgb))
    return out


# ---------------------------------------------------------------- the bake
def _tangent_frames(normals: np.ndarray):
    """Orthonormal (t, b) per unit normal (Duff et al. 2017, branchless)."""
    n = normals
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], 1)
    bt = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], 1)
    return t, bt


def hemisphere_pattern(n: int) -> np.ndarray:
    """(n, 3) cosine-weighted directions around +z: a Fibonacci spiral on the unit disc lifted to
    the hemisphere (Malley's method), so each direction carries the same weight."""
    k = np.arange(n) + 0.5
    r = np.sqrt(k / n)
    phi = k * math.pi * (3.0 - math.sqrt(5.0)) + 0.5  # golden angle; the offset keeps rays off the axes
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - r * r))], 1)


class _Occlusion:
    """Embree occlusion queries over one triangle soup (any hit closer than a distance)."""

    def __init__(self, vertices, faces):
        from embreex import mesh_construction, rtcore_scene

        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = mesh_construction.TriangleMesh(self._scene, np.ascontiguousarray(vertices, np.float32),
                                                    np.ascontiguousarray(faces, np.int32))

    def hit_distance(self, origins, dirs, dists, chunk: int = 1 << 20) -> np.ndarray:
        """(N,) distance to the first hit along origin + t dir, t < dist (dirs unit); inf for none."""
        out = np.empty(len(origins))
        for s in range(0, len(origins), chunk):
            e = min(len(origins), s + chunk)
            hit = self._scene.run(np.ascontiguousarray(origins[s:e], np.float32),
                                  np.ascontiguousarray(dirs[s:e], np.float32),
                                  dists=np.ascontiguousarray(dists[s:e], np.float32), output=1)
            out[s:e] = np.where(hit["primID"] >= 0, hit["tfar"], np.inf)
        return out

    def blocked(self, origins, dirs, dists, chunk: int = 1 << 20) -> np.ndarray:
        """(N,) bool: something lies along origin + t dir for 0 < t < dist (dirs unit)."""
        out = np.empty(len(origins), bool)
        for s in range(0, len(origins), chunk):
            e = min(len(origins), s + chunk)
            # embreex's OCCLUDED answers 0 for an occluded ray and -1 for a free one
            hit = self._scene.run(np.ascontiguousarray(origins[s:e], np.float32),
                                  np.ascontiguousarray(dirs[s:e], np.float32),
                                  dists=np.ascontiguousarray(dists[s:e], np.float32), query="OCCLUDED")
            out[s:e] = np.asarray(hit) >= 0
        return out


def ambient_occlusion(occ: _Occlusion, origins: np.ndarray, normals: np.ndarray,
                      params: LightingParams = LightingParams()) -> np.ndarray:
    """(N,) ambient occlusion in [0, 1] (1: open): one minus the mean over cosine-weighted
    hemisphere rays of the occlusion (1 - t / ao_distance_m) of a hit at distance t, so that a
    wall 5 cm away darkens much more than one 80 cm away (0 for no hit within the distance)."""
    pattern = hemisphere_pattern(params.ao_samples)
    t, b = _tangent_frames(normals)
    n_pts = len(origins)
    dist = np.full(n_pts, params.ao_distance_m)
    occluded = np.zeros(n_pts)
    for d in pattern:  # one direction for every point at a time: memory stays O(N)
        dirs = d[0] * t + d[1] * b + d[2] * normals
        hit = occ.hit_distance(origins, dirs, dist)
        occluded += np.clip(1.0 - hit / params.ao_distance_m, 0.0, 1.0)
    return 1.0 - occluded / len(pattern)


def direct_light(occ: _Occlusion, origins: np.ndarray, normals: np.ndarray, lights: list[AreaLight],
                 params: LightingParams = LightingParams()) -> np.ndarray:
    """(N, 3) linear irradiance from the area lights, with soft shadows."""
    out = np.zeros((len(origins), 3))
    g = params.shadow_grid
    uv = (np.arange(g) + 0.5) / g * 2.0 - 1.0  # stratified sample centres in [-1, 1]
    su, sv = np.meshgrid(uv, uv, indexing="ij")
    su, sv = su.ravel(), sv.ravel()
    for light in lights:
        c, hu, hv = (np.asarray(x, float) for x in (light.centre, light.half_u, light.half_v))
        ln = np.asarray(light.normal, float)
        inten = np.asarray(light.intensity, float)
        # points that can see the light's plane from its front, near enough
        to_c = c - origins
        dist_c = np.linalg.norm(to_c, axis=1)
        cand = np.nonzero((dist_c < params.max_light_distance_m) & ((origins - c) @ ln > 0.0))[0]
        if len(cand) == 0:
            continue
        sample_area = light.area / len(su)
        soft = sample_area / math.pi  # 1 / (d^2 + R^2): a disc of the sample's area seen on axis
        acc = np.zeros(len(cand))
        p, nrm = origins[cand], normals[cand]
        for a, bb in zip(su, sv):
            s = c + a * hu + bb * hv
            d = s - p
            dist = np.linalg.norm(d, axis=1)
            dirs = d / dist[:, None]
            cos_v = np.einsum("ij,ij->i", dirs, nrm)
            cos_l = -(dirs @ ln)
            ok = np.nonzero((cos_v > 0.0) & (cos_l > 0.0))[0]
            if len(ok) == 0:
                continue
            vis = ~occ.blocked(p[ok], dirs[ok], dist[ok] - SURFACE_OFFSET_M)
            acc[ok] += vis * cos_v[ok] * cos_l[ok] / (dist[ok] ** 2 + soft)
        out[cand] += acc[:, None] * inten[None, :] / len(su)
    return out


def bake_vertex_light(scene_vertices: np.ndarray, scene_faces: np.ndarray, points: np.ndarray,
                      normals: np.ndarray, lights: list[AreaLight],
                      params: LightingParams = LightingParams(), ambient_direction=None) -> np.ndarray:
    """(N, 3) linear light at surface `points` (N, 3) with unit `normals` (N, 3) in the scene of
    all triangles (scene_vertices (V, 3), scene_faces (F, 3)). The points should lie just inside
    their surface's extent (a corner vertex nudged off the edge): each ray starts
    SURFACE_OFFSET_M off the surface along the normal. ambient_direction: unit (3,) where the
    ambient light is strongest, None for uniform ambient light."""
    points = np.asarray(points, float).reshape(-1, 3)
    normals = np.asarray(normals, float).reshape(-1, 3)
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    if len(points) == 0:
        return np.zeros((0, 3))
    occ = _Occlusion(scene_vertices, scene_faces)
    origins = points + SURFACE_OFFSET_M * normals
    ao = ambient_occlusion(occ, origins, normals, params)
    ambient = params.ambient * ao
    if ambient_direction is not None:
        d = np.asarray(ambient_direction, float)
        ambient = ambient * (1.0 + params.ambient_directionality * (normals @ (d / np.linalg.norm(d))))
    ambient = ambient[:, None] * np.asarray(params.ambient_rgb, float)[None, :]
    return ambient + direct_light(occ, origins, normals, lights, params)


def tone_map(linear: np.ndarray, params: LightingParams = LightingParams()) -> np.ndarray:
    """(N, 3) linear light -> (N, 4) uint8 RGBA (alpha 255): 255 x (1 - exp(-exposure x))."""
    y = 1.0 - np.exp(-params.exposure * np.maximum(np.asarray(linear, float), 0.0))
    rgb = np.clip(np.round(255.0 * y), 0, 255).astype(np.uint8)
    return np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)


__all__ = ["AreaLight", "LightingParams", "grid_lines", "ceiling_lights", "hemisphere_pattern",
           "ambient_occlusion", "direct_light", "bake_vertex_light", "tone_map", "SURFACE_OFFSET_M"]
