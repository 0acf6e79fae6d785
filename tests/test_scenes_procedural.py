"""Procedural scenes: files, semantics, determinism, textures and walkability checked against an
independent ray-cast walkability grid (not the generator's own room graph)."""
import json

import numpy as np
import pytest
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from datagen.scenes import procedural
from datagen.scenes.hm3d import parse_semantic_txt
from datagen.sim.camera import look_at
from datagen.scenes.procedural import SceneGenerationError, generate
from datagen.scenes.semantic import RegionLookup
from datagen.scenes.textures import KINDS, make_texture

PRESET_FLOORS = {"apartment": {1}, "loft": {1}, "multi-floor": {2, 3}, "house": {2}}


# Its module-scoped fixture is built once: the file's tests stay on one xdist worker (`make test`).
pytestmark = pytest.mark.xdist_group("scenes_procedural")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    out = tmp_path_factory.mktemp("proc")
    return {p: generate(11, out, preset=p, texture_size=128) for p in PRESET_FLOORS}


def _rooms(scene):
    return json.loads(open(scene.metadata["rooms_json"]).read())


def _walk_grid(mesh, cell=0.1, agent_height=1.5, max_climb=0.2, erode=2, any_orientation=False):
    """Walkable nodes from the mesh alone: every upward-facing surface hit by vertical rays on a
    cell grid with `agent_height` free above it, 4-connected where the height step <= max_climb
    and no face stands in the way (horizontal rays at 0.3 m and 1.0 m),
    eroded `erode` cells (0.2 m: covers the 0.1 m default agent radius and datagen's 0.18 m).
    any_orientation: every horizontal face is a candidate floor, as in navigation that cannot
    trust the normals of scanned meshes. Returns node xyz, the kept mask and a sparse graph."""
    lo, hi = mesh.bounds
    xs = np.arange(lo[0] + 0.0137, hi[0], cell)
    zs = np.arange(lo[2] + 0.0137, hi[2], cell)
    gx, gz = np.meshgrid(xs, zs, indexing="ij")
    origins = np.stack([gx.ravel(), np.full(gx.size, hi[1] + 1.0), gz.ravel()], 1)
    dirs = np.tile([0.0, -1.0, 0.0], (len(origins), 1))
    tri, ray, loc = mesh.ray.intersects_id(origins, dirs, multiple_hits=True, return_locations=True)
    up = np.abs(mesh.face_normals[tri][:, 1]) > 0.7 if any_orientation else mesh.face_normals[tri][:, 1] > 0.7
    nodes = {}  # (i, j) -> list of (y, node index)
    pts = []
    order = np.lexsort((loc[:, 1], ray))
    tri, ray, loc, up = tri[order], ray[order], loc[order], up[order]
    for r in np.unique(ray):
        sel = np.nonzero(ray == r)[0]
        ys = loc[sel, 1]
        for k, s in enumerate(sel):
            if not up[s]:
                continue
            above = ys[ys > ys[k] + 1e-4]
            if len(above) and above.min() - ys[k] < agent_height:
                continue
            i, j = divmod(int(r), len(zs))
            nodes.setdefault((i, j), []).append((ys[k], len(pts)))
            pts.append(loc[s])
    pts = np.asarray(pts)

    def neighbours(i, j, y):
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            for yy, n in nodes.get((i + di, j + dj), []):
                if abs(yy - y) <= max_climb:
                    yield n
    # erode: repeatedly keep nodes whose four neighbours are all still kept
    keep = np.ones(len(pts), bool)
    for _ in range(erode):
        nxt = keep.copy()
        for (i, j), lst in nodes.items():
            for y, n in lst:
                nb = [m for m in neighbours(i, j, y) if keep[m]]
                nxt[n] = keep[n] and len(nb) == 4
        keep = nxt
    rows, cols = [], []
    for (i, j), lst in nodes.items():
        for y, n in lst:
            if not keep[n]:
                continue
            for m in neighbours(i, j, y):
                if keep[m]:
                    rows.append(n)
                    cols.append(m)
    rows, cols = np.asarray(rows, int), np.asarray(cols, int)
    # vertical faces (furniture sides) block a step: horizontal rays at knee and chest height
    free = np.ones(len(rows), bool)
    step = pts[cols] - pts[rows]
    step[:, 1] = 0.0
    for h in (0.3, 1.0):
        o = pts[rows] + np.array([0.0, h, 0.0])
        t, r, loc = mesh.ray.intersects_id(o, step / cell, multiple_hits=False, return_locations=True)
        hit = np.linalg.norm(loc - o[r], axis=1) <= cell + 1e-6
        free[r[hit]] = False
    rows, cols = rows[free], cols[free]
    w = np.linalg.norm(pts[cols] - pts[rows], axis=1)
    graph = coo_matrix((w, (rows, cols)), shape=(len(pts), len(pts))).tocsr()
    return pts, keep, graph


def _region_by_rect(doc, p):
    for r in doc["rooms"]:
        for x0, z0, x1, z1 in r["floor_rects"]:
            if x0 <= p[0] <= x1 and z0 <= p[2] <= z1 and abs(p[1] - r["y_floor"]) < 0.05:
                return r["region_id"]
    return -1


@pytest.mark.slow
@pytest.mark.parametrize("preset", list(PRESET_FLOORS))
def test_preset_files_semantics_and_layout(scenes, preset):
    s = scenes[preset]
    folder = s.mesh_path.parent
    assert s.scene_id == f"proc-{preset}-11" and s.category == preset and s.navmesh_path is None
    for p in (s.mesh_path, s.semantic_mesh_path, s.semantic_txt_path, folder / "preview.png",
              folder / f"{s.scene_id}.rooms.json"):
        assert p.is_file() and p.stat().st_size > 0, p
    doc = _rooms(s)
    assert len(doc["floors"]) in PRESET_FLOORS[preset] and s.metadata["floors"] == len(doc["floors"])
    living = [r for r in doc["rooms"] if r["type"] not in ("hallway", "staircase", "landing")]
    lo, hi = procedural.PRESET_DEFAULTS[preset]["rooms"]
    # open-plan floors cap rooms at one per 5 m of length, so the low end can fall short
    assert min(lo, 2 * len(doc["floors"])) <= len(living) <= hi
    assert len(doc["stairs"]) == len(doc["floors"]) - 1
    for st in doc["stairs"]:
        assert st["rise"] <= 0.18 and st["n_steps"] * st["rise"] == pytest.approx(doc["floor_height"], abs=1e-3)
    for d in doc["doors"]:
        assert d["span"][1] - d["span"][0] >= 0.9 and d["height"] >= 2.0
    assert all(r["ceiling_height"] >= 2.5 for r in doc["rooms"])

    objects = parse_semantic_txt(s.semantic_txt_path)
    assert len({o.color for o in objects}) == len(objects)  # unique colours
    assert {o.region_id for o in objects} == {r["region_id"] for r in doc["rooms"]}
    cats = {o.category for o in objects}
    assert {"floor", "wall", "door frame"} <= cats and ("stairs" in cats) == (len(doc["floors"]) > 1)

    # the semantic GLB has the textured GLB's geometry, node by node, coloured by object
    tex = trimesh.load(s.mesh_path, force="scene")
    sem = trimesh.load(s.semantic_mesh_path, force="scene")
    assert list(tex.geometry) == list(sem.geometry)
    colour_of = {o.id: o.color for o in objects}
    for name, g in tex.geometry.items():
        h = sem.geometry[name]
        np.testing.assert_array_equal(g.vertices, h.vertices)
        np.testing.assert_array_equal(g.faces, h.faces)
        obj_id = int(name[3:7])
        assert np.all(h.visual.vertex_colors[:, :3] == colour_of[obj_id])
    n_tris = sum(len(g.faces) for g in tex.geometry.values())
    assert n_tris == s.metadata["num_triangles"] < 50_000


@pytest.mark.slow
@pytest.mark.parametrize("preset", list(PRESET_FLOORS))
def test_walkable_and_long_routes(scenes, preset):
    """Independent check: all rooms walkable and connected, a route of >= 10 m between rooms."""
    s = scenes[preset]
    doc = _rooms(s)
    mesh = trimesh.load(s.mesh_path, force="mesh")
    pts, keep, graph = _walk_grid(mesh)
    n_comp, labels = connected_components(graph, directed=False)
    kept = np.nonzero(keep)[0]
    regions = np.array([_region_by_rect(doc, p) for p in pts])
    # the biggest component holding room floors
    floor_nodes = kept[regions[kept] >= 0]
    main = np.bincount(labels[floor_nodes]).argmax()
    in_main = floor_nodes[labels[floor_nodes] == main]
    assert set(regions[in_main]) == {r["region_id"] for r in doc["rooms"]}, "some room is not reachable"
    # geodesic from a node of one far room to nodes of other rooms
    a_region = doc["longest_route_regions"][0]
    src = in_main[regions[in_main] == a_region][0]
    dist = dijkstra(graph, directed=False, indices=src)
    other = in_main[regions[in_main] != a_region]
    assert np.max(dist[other]) >= 10.0
    # RegionLookup agrees with the room rectangles on walkable points (lifted to camera height)
    rl = RegionLookup.from_scene(s)
    sample = in_main[:: max(1, len(in_main) // 300)]
    got = rl.regions_of(pts[sample] + np.array([0, 1.2, 0]))
    assert np.mean(got == regions[sample]) > 0.97


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["apartment", "house"])
def test_no_floor_pockets_behind_furniture(scenes, preset):
    """Floor-level walkable cells all join the main component (furniture never walls off a
    pocket, nor leaves headroom inside a tall closed box), even when face orientation is ignored."""
    s = scenes[preset]
    doc = _rooms(s)
    pts, keep, graph = _walk_grid(trimesh.load(s.mesh_path, force="mesh"), erode=1, any_orientation=True)
    _, labels = connected_components(graph, directed=False)
    regions = np.array([_region_by_rect(doc, p) for p in pts])
    at_floor = np.nonzero(keep & (regions >= 0))[0]
    main = np.bincount(labels[at_floor]).argmax()
    stray = at_floor[labels[at_floor] != main]
    # a notch of one or two 10 cm cells between furniture corners is a grid artefact; anything
    # larger (a walled-off corner, headroom inside a wardrobe) is a real pocket
    sizes = np.bincount(labels[stray]) if len(stray) else np.zeros(1, int)
    assert sizes.max() <= 3, pts[stray][:5]


@pytest.mark.slow
def test_deterministic_bytes(tmp_path):
    a = generate(5, tmp_path / "a", preset="multi-floor", texture_size=64)
    b = generate(5, tmp_path / "b", preset="multi-floor", texture_size=64)
    c = generate(6, tmp_path / "c", preset="multi-floor", texture_size=64)
    for name in (f"{a.scene_id}.glb", f"{a.scene_id}.semantic.glb", f"{a.scene_id}.semantic.txt",
                 f"{a.scene_id}.rooms.json", "preview.png"):
        assert (tmp_path / "a" / a.scene_id / name).read_bytes() == (tmp_path / "b" / b.scene_id / name).read_bytes(), name
    assert a.mesh_path.read_bytes() != c.mesh_path.read_bytes()
    assert a.metadata["num_triangles"] == b.metadata["num_triangles"] and a.category == b.category
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "a" / a.scene_id).iterdir())


def test_textures_survive_reload(scenes):
    s = scenes["apartment"]
    tex = trimesh.load(s.mesh_path, force="scene")
    means = set()
    for name, g in tex.geometry.items():
        assert isinstance(g.visual, trimesh.visual.TextureVisuals)
        img = np.asarray(g.visual.material.baseColorTexture.convert("RGB"))
        if "ceiling_lamp" in name:  # a lamp's diffuser: small, near-white
            assert img.mean() > 220
            continue
        assert img.shape == (128, 128, 3) and img.std() > 3
        assert g.visual.uv.shape == (len(g.vertices), 2)
        means.add(tuple(np.round(img.reshape(-1, 3).mean(0)).astype(int)))
    assert len(means) >= 5  # rooms get different textures/palettes


@pytest.mark.parametrize("kind", KINDS)
def test_texture_kinds_tile_seamlessly(kind):
    img = make_texture(kind, np.random.default_rng(0), 128).astype(float)
    assert img.shape == (128, 128, 3) and img.std() > 2
    row_d = np.abs(np.diff(img, axis=0)).mean(axis=(1, 2))
    col_d = np.abs(np.diff(img, axis=1)).mean(axis=(0, 2))
    # the wrap edge is no stronger than the strongest edge inside (grout, plank seams)
    assert np.abs(img[0] - img[-1]).mean() <= 1.5 * row_d.max() + 1.0
    assert np.abs(img[:, 0] - img[:, -1]).mean() <= 1.5 * col_d.max() + 1.0
    assert not np.array_equal(img, make_texture(kind, np.random.default_rng(1), 128))


def test_bad_parameters_are_named(tmp_path):
    with pytest.raises(SceneGenerationError, match="castle"):
        generate(0, tmp_path, preset="castle")
    with pytest.raises(SceneGenerationError, match="wings"):
        generate(0, tmp_path, preset="loft", wings=3)
    with pytest.raises(SceneGenerationError, match="ceiling_height"):
        generate(0, tmp_path, preset="apartment", ceiling_height=2.0)
    with pytest.raises(SceneGenerationError, match="'rooms'.*range"):
        generate(0, tmp_path, preset="apartment", rooms=[1, 2, 3])
    with pytest.raises(SceneGenerationError, match="depth >= 7.9"):
        generate(0, tmp_path, preset="apartment", depth=6.0)


def test_ranges_from_yaml_lists(tmp_path):
    """Ranges given as YAML lists (OmegaConf ListConfig) are drawn like tuples."""
    from omegaconf import OmegaConf
    params = OmegaConf.create({"rooms": [5, 5], "length": [15.0, 15.0], "texture_size": 32})
    s = generate(2, tmp_path, preset="apartment", **dict(params))
    doc = _rooms(s)
    assert sum(r["type"] != "hallway" for r in doc["rooms"]) == 5
    assert doc["params"]["length"] == 15.0


def test_builtin_simulator_sees_closed_rooms(scenes):
    """Through the builtin backend (when present): from inside every room, looking four ways,
    every pixel hits a surface (no gaps to the outside) and region_of names the room."""
    pytest.importorskip("datagen.sim.builtin", reason="builtin simulator backend not available")
    from datagen.sim import open_scene
    from slamformer.core.geometry import make_intrinsics

    s = scenes["multi-floor"]
    doc = _rooms(s)
    K = make_intrinsics(40.0, 40.0, 31.5, 23.5)
    with open_scene(s, "builtin") as sim:
        for r in doc["rooms"]:
            x0, z0, x1, z1 = r["floor_rects"][0]
            eye = np.array([(x0 + x1) / 2, r["y_floor"] + 1.4, (z0 + z1) / 2])
            assert sim.region_of(eye) == r["region_id"]
            for yaw in np.deg2rad([0, 90, 180, 270]):
                fwd = np.array([np.cos(yaw), 0.0, np.sin(yaw)])
                down = np.array([0.0, -1.0, 0.0])
                cam2world = np.eye(4)
                cam2world[:3, :3] = np.stack([np.cross(down, fwd), down, fwd], axis=1)  # OpenCV x, y, z
                cam2world[:3, 3] = eye
                rgb, depth = sim.render(K, 64, 48, cam2world)
                assert (depth > 0).all(), (r["name"], yaw)
                assert rgb.reshape(-1, 3).std(axis=0).max() > 2  # textured, not flat


def test_texture_palettes_are_natural_and_keep_contrast():
    """Interior colours: no saturated purple/magenta (the old random hues gave purple damask and
    magenta tiles), saturation at most that of terracotta; patterns keep enough grey-level
    contrast to be tracked. HSV from matplotlib, grey level as BT.601 luma."""
    from matplotlib.colors import rgb_to_hsv

    from datagen.scenes.textures import KINDS, make_texture

    for kind in KINDS:
        sat, purple, grey_std = [], [], []
        for seed in range(12):
            img = make_texture(kind, np.random.default_rng(seed), 64).astype(float) / 255
            hsv = rgb_to_hsv(img)
            sat.append(hsv[..., 1].mean())
            purple.append(np.mean((hsv[..., 0] > 0.72) & (hsv[..., 0] < 0.95) & (hsv[..., 1] > 0.3)))
            grey_std.append((255 * img @ [0.299, 0.587, 0.114]).std())
        assert max(sat) < 0.6 and max(purple) < 0.01, kind
        if kind in ("tiles", "wood", "wallpaper_stripes", "wallpaper_damask", "brick"):
            assert np.mean(grey_std) > 12.0, (kind, np.mean(grey_std))


@pytest.mark.parametrize("facing", ["-z", "+z", "-x", "+x"])
def test_shelf_is_an_open_unit_with_boards(facing):
    from datagen.scenes.layout import _furniture_boxes

    x0, z0 = 1.0, 2.0
    x1, z1 = (x0 + 1.2, z0 + 0.35) if facing in ("-z", "+z") else (x0 + 0.35, z0 + 1.2)
    boxes = np.array(_furniture_boxes("shelf", x0, z0, x1, z1, 0.5, 1.8, facing))  # floor at y = 0.5
    lo, hi = boxes[:, :3], boxes[:, 3:]
    assert (lo >= [x0 - 1e-9, 0.5 - 1e-9, z0 - 1e-9]).all() and (hi <= [x1 + 1e-9, 2.3 + 1e-9, z1 + 1e-9]).all()
    full = np.isclose(lo[:, 0], x0) & np.isclose(hi[:, 0], x1) & np.isclose(lo[:, 2], z0) & np.isclose(hi[:, 2], z1)
    boards = np.sort(lo[full, 1])
    assert len(boards) >= 5 and np.isclose(boards[0], 0.5) and np.isclose(hi[full, 1].max(), 2.3)
    assert np.diff(boards).max() <= 0.4
    # the middle of every compartment is empty (open front), the back panel is on the wall side
    centre_xz = np.array([(x0 + x1) / 2, (z0 + z1) / 2])
    for a, b in zip(boards[:-1], boards[1:]):
        p = np.array([centre_xz[0], (a + b) / 2 + 0.01, centre_xz[1]])
        assert not ((lo <= p) & (p <= hi)).all(axis=1).any()
    axis, side = {"-z": (2, z0), "+z": (2, z1), "-x": (0, x0), "+x": (0, x1)}[facing]
    back = [k for k in range(len(boxes)) if np.isclose(hi[k, 1] - lo[k, 1], 1.8)
            and (np.isclose(lo[k, axis], side) or np.isclose(hi[k, axis], side)) and hi[k, axis] - lo[k, axis] < 0.05
            and (hi[k, 2 - axis] - lo[k, 2 - axis]) > 1.0]
    assert len(back) == 1




@pytest.mark.slow
def test_windows_show_a_backdrop_at_its_recorded_depth(scenes):
    """Exterior walls have windows; a ray through a window's centre ends on the backdrop recorded
    in rooms.json (finite, exact depth), unless furniture stands in front; nothing behind a
    window is navigable; the windows are annotated objects."""
    from datagen.sim import open_scene
    from datagen.sim.camera import make_intrinsics

    seen_through = 0
    total = 0
    for preset, scene in scenes.items():
        doc = _rooms(scene)
        assert "window" in scene.semantic_txt_path.read_text() or not doc["windows"]
        with open_scene(scene) as sim:
            K = make_intrinsics(40.0, 40.0, 15.5, 15.5)
            for w in doc["windows"]:
                total += 1
                c = 0.5 * (w["span"][0] + w["span"][1])
                y = 0.5 * (w["sill_y"] + w["top_y"])
                inward = -w["outward"]
                along = np.array([1.0, 0.0, 0.0]) if w["axis"] == "x" else np.array([0.0, 0.0, 1.0])
                centre = np.array([w["coord"], y, c]) if w["axis"] == "x" else np.array([c, y, w["coord"]])
                eye = centre + inward * 1.0 * along
                _, depth = sim.render(K, 32, 32, look_at(eye, centre))
                box = np.asarray(w["backdrop_box"]).reshape(2, 3)
                back = np.abs(box[:, 0 if w["axis"] == "x" else 2] - w["coord"]).max()
                d = float(depth[15:17, 15:17].mean())
                assert 0.0 < d <= 1.0 + back + 1e-3
                if d > 1.05:  # nothing in front of the window: the backdrop's far side
                    assert d == pytest.approx(1.0 + back, abs=1e-3)
                    seen_through += 1
                floor_y = doc["floors"][w["floor"]]["y"]
                for t in np.linspace(0.1, back - 0.1, 5):  # the floor under the backdrop, outside
                    p = centre + w["outward"] * t * along
                    assert not sim.is_navigable(np.array([p[0], floor_y, p[2]]))
    assert total >= 4 and seen_through >= total // 2


def test_windows_can_be_turned_off(tmp_path):
    from datagen.scenes.procedural import generate

    with_w = generate(2, tmp_path / "a", preset="apartment", texture_size=32, lighting=False)
    without = generate(2, tmp_path / "b", preset="apartment", texture_size=32, lighting=False, windows=False)
    assert _rooms(with_w)["windows"] and not _rooms(without)["windows"]
    assert "window" not in without.semantic_txt_path.read_text()
    with pytest.raises(Exception, match="windows"):
        generate(2, tmp_path / "c", preset="apartment", windows="yes")
