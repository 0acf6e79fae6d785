"""Baked lighting of the procedural scenes (datagen.scenes.lighting): ambient occlusion against an
independent Monte Carlo estimate (trimesh's pure-numpy ray caster, random directions), direct
light against a brute-force integral over the light's area, shadows, the subdivided surfaces
(area, extent, UVs, winding), COLOR_0 through export, reload and the builtin renderer, and the
triangle budget of every preset."""
import json

import numpy as np
import pytest
import trimesh

from datagen.scenes import lighting, procedural
from datagen.scenes.lighting import AreaLight, LightingParams, bake_vertex_light, grid_lines, tone_map
from datagen.scenes.textures import TEXTURE_TILE_M
from datagen.sim.camera import look_at

# The module-scoped scenes below are built once: the file's tests stay on one xdist worker (`make test`).
pytestmark = pytest.mark.xdist_group("scenes_lighting")
PARAMS = LightingParams()


def _room(size=(4.0, 2.5, 4.0), extra=()):
    """A closed box room [0, sx] x [0, sy] x [0, sz] (12 triangles) plus `extra` boxes (x0, y0, z0, x1, y1, z1)."""
    meshes = [trimesh.creation.box(bounds=[[0, 0, 0], size])]
    meshes += [trimesh.creation.box(bounds=[b[:3], b[3:]]) for b in extra]
    m = trimesh.util.concatenate(meshes)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _ceiling_light(x, z, y=2.48, size=0.6, power=PARAMS.light_intensity):
    h = size / 2
    return AreaLight((x, y, z), (h, 0.0, 0.0), (0.0, 0.0, h), (0.0, -1.0, 0.0), (power, power, power))


def _ao_monte_carlo(vertices, faces, point, normal, n=6000, seed=0, dist=PARAMS.ao_distance_m):
    """1 - mean(1 - t/dist) over random cosine-weighted directions, with trimesh's numpy ray caster."""
    rng = np.random.default_rng(seed)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    caster = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    normal = np.asarray(normal, float)
    # cosine-weighted: a uniform direction on the sphere plus the normal, normalised
    d = rng.normal(size=(n, 3))
    d = d / np.linalg.norm(d, axis=1, keepdims=True) + normal
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origin = np.asarray(point, float) + lighting.SURFACE_OFFSET_M * normal
    locs, ray_idx, _ = caster.intersects_location(np.tile(origin, (n, 1)), d, multiple_hits=True)
    t = np.full(n, np.inf)
    dd = np.linalg.norm(locs - origin, axis=1)
    np.minimum.at(t, ray_idx, dd)
    return 1.0 - np.mean(np.clip(1.0 - t / dist, 0.0, 1.0))


def _bake(vertices, faces, points, normals, lights=(), params=PARAMS):
    return bake_vertex_light(vertices, faces, np.asarray(points, float), np.asarray(normals, float), list(lights), params)


# ---------------------------------------------------------------- ambient occlusion
def test_ambient_occlusion_matches_monte_carlo_and_darkens_corners():
    v, f = _room()
    occ = lighting._Occlusion(v, f)
    up = np.array([0.0, 1.0, 0.0])
    cases = {"centre": (2.0, 0.0, 2.0), "near wall": (0.15, 0.0, 2.0), "corner": (0.003, 0.0, 0.003),
             "mid-wall": (0.0, 1.2, 2.0)}
    normals = {"mid-wall": np.array([1.0, 0.0, 0.0])}
    ao = {}
    for name, p in cases.items():
        n = normals.get(name, up)
        ao[name] = lighting.ambient_occlusion(occ, np.array([p]) + lighting.SURFACE_OFFSET_M * n, n[None], PARAMS)[0]
        ref = _ao_monte_carlo(v, f, p, n)
        # 64 fixed directions against 6000 random ones (std of the reference ~0.004)
        assert abs(ao[name] - ref) < 0.04, (name, ao[name], ref)
    assert ao["centre"] == 1.0 and ao["mid-wall"] == 1.0  # nothing within 1 m
    assert ao["corner"] < ao["near wall"] < ao["centre"]
    assert ao["corner"] < 0.75


def test_a_point_under_a_table_is_in_shadow():
    table = [(1.5, 0.72, 1.5, 2.5, 0.76, 2.5)]  # a 1 m tabletop (legs left out)
    v, f = _room(extra=table)
    light = _ceiling_light(2.0, 2.0)
    pts = [(2.0, 0.0, 2.0), (3.5, 0.0, 2.0), (0.5, 0.0, 2.0)]
    lit = _bake(v, f, pts, [(0, 1, 0)] * 3, [light])
    ambient = _bake(v, f, pts, [(0, 1, 0)] * 3, [])
    direct = lit - ambient
    assert direct[0].max() == 0.0  # every shadow ray from under the table hits the tabletop
    assert direct[1].min() > 0.05 and direct[2].min() > 0.05
    assert lit[0].mean() < 0.7 * lit[1].mean()
    assert ambient[0].mean() < ambient[1].mean()  # the tabletop also occludes the sky above


def test_direct_light_is_lambert_over_the_area():
    """Against a brute-force integral over the light (200 x 200 cells, no shadows in an empty room)."""
    v, f = _room()
    light = _ceiling_light(2.0, 2.0)
    pts = np.array([(3.0, 0.0, 1.2), (0.0, 1.0, 2.5), (3.0, 0.0, 1.2)])
    nrm = np.array([(0, 1, 0), (1, 0, 0), (0, -1, 0)], float)
    got = _bake(v, f, pts, nrm, [light]) - _bake(v, f, pts, nrm, [])
    g = (np.arange(200) + 0.5) / 200 * 0.6 - 0.3
    sx, sz = np.meshgrid(g, g, indexing="ij")
    samples = np.stack([2.0 + sx.ravel(), np.full(sx.size, 2.48), 2.0 + sz.ravel()], 1)
    for k in range(2):
        d = samples - (pts[k] + lighting.SURFACE_OFFSET_M * nrm[k])
        r = np.linalg.norm(d, axis=1)
        cos_v = d @ nrm[k] / r
        cos_l = d[:, 1] / r  # light normal (0, -1, 0) against -d
        expected = PARAMS.light_intensity * np.mean(np.clip(cos_v, 0, None) * cos_l / r**2)
        np.testing.assert_allclose(got[k], expected, rtol=0.02)
    assert np.all(got[2] == 0.0)  # facing away from the light
    # the light is warm: red above blue where it dominates the (slightly cool) ambient
    warm = lighting.ceiling_lights((1.0, 1.0, 3.0, 3.0), 2.5)  # the generator's light, same place
    assert len(warm) == 1 and np.allclose(warm[0].centre, light.centre)
    full = _bake(v, f, pts[:1], nrm[:1], warm)[0]
    assert full[0] > full[1] > full[2]


def test_facing_the_light_is_brighter_and_bake_is_deterministic():
    v, f = _room()
    light = _ceiling_light(2.0, 2.0)
    p = [(0.0, 1.0, 2.0), (0.0, 1.0, 2.0)]
    towards = _bake(v, f, p, [(1, 0, 0), (0, 1, 0)], [light])  # a wall point facing the room; facing up
    assert towards[0].mean() > towards[1].mean() + 0.1
    again = _bake(v, f, p, [(1, 0, 0), (0, 1, 0)], [light])
    np.testing.assert_array_equal(towards, again)


def test_tone_map():
    rgba = tone_map(np.array([[0.0, 0.5, 100.0]]))
    assert rgba.dtype == np.uint8 and rgba.shape == (1, 4)
    assert rgba[0].tolist() == [0, round(255 * (1 - np.exp(-PARAMS.exposure * 0.5))), 255, 255]


def test_ceiling_lights_follow_the_long_side():
    one = lighting.ceiling_lights((0, 0, 3, 3), 2.5)
    assert len(one) == 1 and np.allclose(one[0].centre, (1.5, 2.48, 1.5))
    hall = lighting.ceiling_lights((0, 0, 12, 1.5), 2.5)
    xs = sorted(lt.centre[0] for lt in hall)
    assert len(hall) == 3 and np.allclose(xs, [2, 6, 10]) and all(lt.centre[2] == 0.75 for lt in hall)
    assert all(lt.area == pytest.approx(PARAMS.light_size_m ** 2) for lt in hall)


# ---------------------------------------------------------------- subdivision
def test_grid_lines():
    g = grid_lines(0.0, 5.0, edge_steps=(0.2,), max_step=0.9)
    assert g[0] == 0.0 and g[-1] == 5.0 and np.all(np.diff(g) > 0)
    assert {0.2, 4.8} <= set(np.round(g, 9)) and np.diff(g).max() <= 0.9 + 1e-9
    g = grid_lines(1.0, 1.3, edge_steps=(0.2,), max_step=0.9)  # too short for an edge line
    assert g.tolist() == [1.0, 1.3]
    g = grid_lines(0.0, 2.0, edge_steps=(), max_step=np.inf, cuts=[0.5, 1.7, 3.0])
    assert g.tolist() == [0.0, 0.5, 1.7, 2.0]


def _triangle_areas_normals(v, faces):
    tri = v[faces].astype(float)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    a = np.linalg.norm(n, axis=1)
    return a / 2, n / a[:, None]


@pytest.mark.parametrize("normal", [(0, 1, 0), (0, -1, 0), (1, 0, 0), (-1, 0, 0), (0, 0, 1), (0, 0, -1)])
def test_subdivided_rectangle_keeps_surface_uv_and_facing(normal):
    axis = int(np.argmax(np.abs(normal)))
    lo = np.array([0.3, 0.2, -1.1])
    hi = np.array([4.1, 2.7, 2.2])
    lo[axis] = hi[axis] = 1.25
    a, b = [k for k in range(3) if k != axis]
    corners = []
    for ca, cb in ((lo[a], lo[b]), (hi[a], lo[b]), (hi[a], hi[b]), (lo[a], hi[b])):
        c = lo.copy()
        c[a], c[b] = ca, cb
        corners.append(c)
    for grid in (procedural.ROOM_GRID, None):
        o = procedural._Object(1, "wall", 0, "m", grid)
        o.quad(corners, normal)
        v, faces, uv = o.arrays()
        area, n = _triangle_areas_normals(v, faces)
        assert area.sum() == pytest.approx((hi[a] - lo[a]) * (hi[b] - lo[b]), rel=1e-6)
        np.testing.assert_allclose(v.min(0), lo, atol=1e-6)
        np.testing.assert_allclose(v.max(0), hi, atol=1e-6)
        np.testing.assert_allclose(n, np.broadcast_to(np.asarray(normal, float), n.shape), atol=1e-6)
        np.testing.assert_allclose(uv, v[:, [a, b]] / TEXTURE_TILE_M, atol=1e-6)
        if grid is None:
            assert len(faces) == 2
        else:
            assert len(faces) > 40
            pts, nrm = o.bake_inputs()
            assert np.all(nrm == np.asarray(normal, float)) and np.abs(pts - v).max() <= 2e-3 + 1e-6
            assert np.all((pts >= lo - 1e-6) & (pts <= hi + 1e-6))


def test_wall_side_with_a_door_opening():
    for grid in (procedural.ROOM_GRID, None):
        o = procedural._Object(1, "wall", 0, "m", grid)
        # wall at z = 0 along x in [0, 5], 2.6 m high, a door x in [1.5, 2.5] up to 2.1 m
        procedural._wall_side(o, "z", 0.0, 0.0, 5.0, 0.0, 2.6, (0, 0, 1), [(1.5, 2.5, 0.0, 2.1)])
        v, faces, _ = o.arrays()
        area, n = _triangle_areas_normals(v, faces)
        assert area.sum() == pytest.approx(5.0 * 2.6 - 1.0 * 2.1, rel=1e-6)
        c = v[faces].mean(1)
        assert not np.any((c[:, 0] > 1.5) & (c[:, 0] < 2.5) & (c[:, 1] < 2.1))
        assert np.allclose(n[:, 2], 1.0)
        # and a window x in [3.2, 4.4] from the sill at 0.9 m to 2.1 m: wall below and above it
        o = procedural._Object(1, "wall", 0, "m", grid)
        procedural._wall_side(o, "z", 0.0, 0.0, 5.0, 0.0, 2.6, (0, 0, 1), [(1.5, 2.5, 0.0, 2.1), (3.2, 4.4, 0.9, 2.1)])
        v, faces, _ = o.arrays()
        area, n = _triangle_areas_normals(v, faces)
        assert area.sum() == pytest.approx(5.0 * 2.6 - 1.0 * 2.1 - 1.2 * 1.2, rel=1e-6)
        c = v[faces].mean(1)
        window = (c[:, 0] > 3.2) & (c[:, 0] < 4.4)
        assert not np.any(window & (c[:, 1] > 0.9) & (c[:, 1] < 2.1))
        assert np.any(window & (c[:, 1] < 0.9)) and np.any(window & (c[:, 1] > 2.1))


# ---------------------------------------------------------------- generated scenes
@pytest.fixture(scope="module")
def lit_and_unlit(tmp_path_factory):
    out = tmp_path_factory.mktemp("lit")
    return (procedural.generate(3, out / "lit", preset="apartment", texture_size=64),
            procedural.generate(3, out / "unlit", preset="apartment", texture_size=64, lighting=False))


@pytest.mark.slow
def test_colour_0_survives_export_and_reload(lit_and_unlit):
    from datagen.sim.render_mesh import KIND_TEXTURE, KIND_TEXTURE_VERTEX_COLOR, load_render_mesh

    lit, unlit = lit_and_unlit
    m = load_render_mesh(lit.mesh_path)
    assert np.all(m.material_kind == KIND_TEXTURE_VERTEX_COLOR)
    grey = m.vertex_colors.astype(float).mean(1)
    assert grey.min() < 100 and grey.max() > 240 and 150 < np.median(grey) < 250
    # the same colours trimesh reads from COLOR_0, node by node
    scene = trimesh.load(lit.mesh_path, force="scene")
    cols = np.concatenate([g.visual.vertex_attributes["color"][:, :3] for g in scene.geometry.values()])
    np.testing.assert_array_equal(np.sort(cols.ravel()), np.sort(m.vertex_colors.ravel()))
    assert np.all(load_render_mesh(unlit.mesh_path).material_kind == KIND_TEXTURE)
    # the semantic mesh stays flat colours per object, on the same (subdivided) geometry
    sem = trimesh.load(lit.semantic_mesh_path, force="scene")
    for name, g in scene.geometry.items():
        h = sem.geometry[name]
        np.testing.assert_array_equal(g.vertices, h.vertices)
        assert len(np.unique(h.visual.vertex_colors, axis=0)) == 1
    assert lit.metadata["num_triangles"] > 3 * unlit.metadata["num_triangles"]
    # one lamp panel per ceiling light, glowing (COLOR_0 = 255), none in the unlit scene
    doc = json.loads(open(lit.metadata["rooms_json"]).read())
    n_lights = sum(len(lighting.ceiling_lights(r["bbox_min"][::2] + r["bbox_max"][::2], r["y_floor"] + r["ceiling_height"]))
                   for r in doc["rooms"] if r["has_ceiling"])
    lamps = [g for name, g in scene.geometry.items() if "ceiling_lamp" in name]
    assert len(lamps) == n_lights > 0 and all(np.all(g.visual.vertex_attributes["color"] == 255) for g in lamps)
    assert not any("ceiling_lamp" in name for name in trimesh.load(unlit.mesh_path, force="scene").geometry)
    assert json.loads(open(lit.metadata["rooms_json"]).read())["generator_version"] == procedural.GENERATOR_VERSION




def _expected_grey(point, normal, lights, daylight):
    """The shading trend by hand: directional ambient (no occlusion) plus the unshadowed Lambert
    term of each light taken at its centre, tone-mapped, grey."""
    e = PARAMS.ambient * (1 + PARAMS.ambient_directionality * normal @ daylight)
    for lt in lights:
        d = np.asarray(lt.centre) - point
        r = np.linalg.norm(d)
        e += PARAMS.light_intensity * max(0.0, d @ normal / r) * max(0.0, -d @ np.asarray(lt.normal) / r) / r**2
    return 1 - np.exp(-PARAMS.exposure * e)


def test_rendered_corner_shows_an_edge_only_when_lit(lit_and_unlit):
    """Through datagen.sim.open_scene (builtin): looking into a room's corner, the brightness of
    each wall near the corner, lit over unlit render of the same pose (the shading alone, the
    texture divides out), differs between the two walls, the one the hand-computed shading
    (directional ambient light plus the ceiling lights) makes brighter brighter; unlit, the
    renderer shows the texture as it is (checked by the material kind in the COLOR_0 test)."""
    from datagen.sim import open_scene
    from slamformer.core.geometry import make_intrinsics

    lit, unlit = lit_and_unlit
    doc = json.loads(open(lit.metadata["rooms_json"]).read())
    W, H = 96, 72
    K = make_intrinsics(48.0, 48.0, 47.5, 35.5)
    checked = 0
    daylight = procedural.daylight_direction(3)
    with open_scene(lit, "builtin") as s_lit, open_scene(unlit, "builtin") as s_unlit:
        for r in doc["rooms"]:
            if r["type"] in ("hallway", "staircase", "landing"):
                continue
            x0, z0, x1, z1 = r["floor_rects"][0]
            y0 = r["y_floor"]
            lights = lighting.ceiling_lights((x0, z0, x1, z1), y0 + r["ceiling_height"])
            eye = np.array([(x0 + x1) / 2, y0 + 1.3, (z0 + z1) / 2])
            for cx, cz in ((x0, z0), (x0, z1), (x1, z0), (x1, z1)):
                T = look_at(eye, (cx, y0 + 1.3, cz))
                rgb_l, depth = s_lit.render(K, W, H, T)
                rgb_u, depth_u = s_unlit.render(K, W, H, T)
                u, v = np.meshgrid(np.arange(W), np.arange(H))
                rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
                world = (rays * depth[..., None]) @ T[:3, :3].T + T[:3, 3]
                band = (world[..., 1] > y0 + 0.8) & (world[..., 1] < y0 + 1.8) & (depth > 0)
                np.testing.assert_array_equal(depth[band], depth_u[band])  # the same walls (lamps aside)
                dx, dz = np.abs(world[..., 0] - cx), np.abs(world[..., 2] - cz)
                on_x = band & (dx < 0.01) & (dz > 0.05) & (dz < 0.8)  # the wall x = cx, near the corner
                on_z = band & (dz < 0.01) & (dx > 0.05) & (dx < 0.8)
                if on_x.sum() < 60 or on_z.sum() < 60:
                    continue  # furniture in front of the corner
                grey_l = rgb_l.astype(float).mean(-1)
                grey_u = rgb_u.astype(float).mean(-1)
                ratio_x = grey_l[on_x].sum() / grey_u[on_x].sum()
                ratio_z = grey_l[on_z].sum() / grey_u[on_z].sum()
                mid = np.array([cx, y0 + 1.3, cz])
                n_x = np.array([1.0 if cx == x0 else -1.0, 0, 0])
                n_z = np.array([0, 0, 1.0 if cz == z0 else -1.0])
                e_x = _expected_grey(mid + 0.4 * np.array([0, 0, np.sign((z0 + z1) / 2 - cz)]), n_x, lights, daylight)
                e_z = _expected_grey(mid + 0.4 * np.array([np.sign((x0 + x1) / 2 - cx), 0, 0]), n_z, lights, daylight)
                if max(e_x, e_z) < 1.04 * min(e_x, e_z):
                    continue  # a nearly symmetric corner: no edge expected
                brighter, darker = (ratio_x, ratio_z) if e_x > e_z else (ratio_z, ratio_x)
                assert brighter > 1.03 * darker, (r["name"], (cx, cz), ratio_x, ratio_z, e_x, e_z)
                assert 0.3 < darker < brighter <= 1.0
                checked += 1
    assert checked >= 6


@pytest.mark.slow
@pytest.mark.parametrize("preset", procedural.PRESETS)
def test_triangle_budget_of_every_preset(preset):
    """Meshing alone (no bake), a few seeds per preset: lit scenes stay under TRIANGLE_BUDGET
    (well under the builtin rasteriser's limit), a few times the unlit count."""
    from datagen.sim.raycast import RASTER_MAX_FACES

    assert procedural.TRIANGLE_BUDGET <= 0.6 * 20_000 <= RASTER_MAX_FACES
    for seed in range(3):
        layout, p, *_, rng = procedural.plan_scene(seed, preset, {})
        lit, _ = procedural.mesh_scene(layout, rng, True)
        unlit, _ = procedural.mesh_scene(layout, rng, False)
        n_lit = sum(len(f) for o in lit for f in o.faces)
        n_unlit = sum(len(f) for o in unlit for f in o.faces)
        assert 3 * n_unlit < n_lit <= procedural.TRIANGLE_BUDGET, (seed, n_lit, n_unlit)


def test_lighting_parameter_is_checked(tmp_path):
    with pytest.raises(procedural.SceneGenerationError, match="lighting"):
        procedural.generate(0, tmp_path, preset="apartment", lighting="yes")
