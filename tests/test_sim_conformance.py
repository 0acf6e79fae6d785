"""Conformance of every simulator backend to the interface in datagen/sim/base.py.

The same tests run against each backend present: "builtin" always, "habitat" where habitat_sim
imports. Test scenes are built here with trimesh and written as GLB: a closed textured box room
(analytic depth, surface accuracy, reprojection, texture orientation) and two rooms joined by a
doorway (paths). Expected values come from independent computation: plane intersections done by
hand, trimesh's closest-point queries, trimesh's own ray caster for wall clearance.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from datagen.scenes.base import SceneDescription
from datagen.sim import SimulatorError, open_scene
from datagen.sim.camera import look_at
from slamformer.core.geometry import depth_to_world_points, make_intrinsics, project_points

HABITAT = importlib.util.find_spec("habitat_sim") is not None
NAVIGATION = importlib.util.find_spec("datagen.sim.navigation") is not None
BACKENDS = [
    "builtin",
    pytest.param("habitat", marks=pytest.mark.skipif(not HABITAT, reason="habitat_sim does not import here "
                                                     "(conda install habitat-sim headless -c conda-forge -c aihabitat)")),
]
# z-depth tolerance: the builtin ray caster is exact to float32 rounding; habitat reads a
# rasterised depth buffer.
DEPTH_ATOL = {"builtin": 1e-5, "habitat": 2e-3}
# Height of navigable points above the true floor: the builtin grid puts them on the surface;
# habitat's Recast navmesh quantises heights to cell_height (0.2 m), up to half of it above.
NAV_Y_ATOL = {"builtin": 0.05, "habitat": 0.15}
needs_nav = pytest.mark.skipif(not NAVIGATION, reason="datagen.sim.navigation (NavGrid) is not in the tree yet")

# Room interior: x in [-2, 2], y (up) in [0, 2.5], z in [-3, 3]; walls 0.1 m thick outside it.
ROOM_X, ROOM_H, ROOM_Z = 2.0, 2.5, 3.0
WALL = 0.1
TOP_COLOR, BOTTOM_COLOR = (220, 40, 40), (40, 40, 220)  # far-wall texture halves (V orientation)
LEFT_COLOR, RIGHT_COLOR = (30, 200, 30), (230, 230, 30)  # side-wall texture halves (U orientation)


# ---------------------------------------------------------------- scene construction helpers
def _planar_uv_box(extents, center, image, uv_fn=None) -> trimesh.Trimesh:
    """A box with per-face-corner UVs from the axis plane each face lies in (1 UV unit = 1 m),
    or from uv_fn(points, normals) -> (n, 2)."""
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(center)
    box = box.copy()
    box.unmerge_vertices()
    corners = box.vertices
    vertex_face = np.empty(len(corners), np.int64)
    vertex_face[box.faces.reshape(-1)] = np.repeat(np.arange(len(box.faces)), 3)
    normals = box.face_normals[vertex_face]
    if uv_fn is None:
        axis = np.abs(normals).argmax(axis=1)
        uv = np.where(axis[:, None] == 0, corners[:, [2, 1]],
                      np.where(axis[:, None] == 1, corners[:, [0, 2]], corners[:, [0, 1]]))
    else:
        uv = uv_fn(corners, normals)
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=image, baseColorFactor=[255, 255, 255, 255])
    box.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    return box


def _noise_texture(seed: int, size: int = 64) -> Image.Image:
    """Smooth random texture (bilinear-upsampled noise) so two views' colours can be compared."""
    rng = np.random.default_rng(seed)
    small = rng.integers(30, 225, (size // 8, size // 8, 3)).astype(np.uint8)
    return Image.fromarray(small).resize((size, size), Image.BILINEAR)


def _halves_texture(first, second, split_rows: bool) -> Image.Image:
    arr = np.zeros((64, 64, 3), np.uint8)
    if split_rows:  # top rows `first`, bottom rows `second`
        arr[:32], arr[32:] = first, second
    else:  # left columns `first`, right columns `second`
        arr[:, :32], arr[:, 32:] = first, second
    return Image.fromarray(arr)


def _far_wall_uv(points, normals):
    # u across the wall (x from -2..2 -> 0..1), v up (y 0..2.5 -> 0..1): texture top = ceiling side.
    return np.c_[(points[:, 0] + ROOM_X) / (2 * ROOM_X), points[:, 1] / ROOM_H]


def _side_wall_uv(points, normals):
    # u along z (-3..3 -> 0..1), v up.
    return np.c_[(points[:, 2] + ROOM_Z) / (2 * ROOM_Z), points[:, 1] / ROOM_H]


def build_box_room(path) -> trimesh.Scene:
    """Closed room; the far wall (z = +3) and the x = +2 wall carry orientation textures."""
    parts = {
        "floor": _planar_uv_box([2 * ROOM_X + 2 * WALL, WALL, 2 * ROOM_Z + 2 * WALL], [0, -WALL / 2, 0], _noise_texture(1)),
        "ceiling": _planar_uv_box([2 * ROOM_X + 2 * WALL, WALL, 2 * ROOM_Z + 2 * WALL], [0, ROOM_H + WALL / 2, 0], _noise_texture(2)),
        "wall_far": _planar_uv_box([2 * ROOM_X, ROOM_H, WALL], [0, ROOM_H / 2, ROOM_Z + WALL / 2],
                                   _halves_texture(TOP_COLOR, BOTTOM_COLOR, split_rows=True), _far_wall_uv),
        "wall_near": _planar_uv_box([2 * ROOM_X, ROOM_H, WALL], [0, ROOM_H / 2, -ROOM_Z - WALL / 2], _noise_texture(3)),
        "wall_right": _planar_uv_box([WALL, ROOM_H, 2 * ROOM_Z], [ROOM_X + WALL / 2, ROOM_H / 2, 0],
                                     _halves_texture(LEFT_COLOR, RIGHT_COLOR, split_rows=False), _side_wall_uv),
        "wall_left": _planar_uv_box([WALL, ROOM_H, 2 * ROOM_Z], [-ROOM_X - WALL / 2, ROOM_H / 2, 0], _noise_texture(4)),
    }
    scene = trimesh.Scene()
    for name, mesh in parts.items():
        scene.add_geometry(mesh, geom_name=name)
    scene.export(str(path))
    return scene


def build_two_rooms(path) -> trimesh.Scene:
    """Rooms x in [-4, 0] and [0, 4], z in [-2, 2], height 2.5, joined by a 1 m wide, 2.1 m high
    doorway in the wall x = 0 at z in [-1.5, -0.5]."""
    tex = _noise_texture(5)
    L, D, H = 4.0, 2.0, 2.5
    boxes = [
        ([2 * L + 2 * WALL, WALL, 2 * D + 2 * WALL], [0, -WALL / 2, 0]),  # floor
        ([2 * L + 2 * WALL, WALL, 2 * D + 2 * WALL], [0, H + WALL / 2, 0]),  # ceiling
        ([2 * L, H, WALL], [0, H / 2, D + WALL / 2]),
        ([2 * L, H, WALL], [0, H / 2, -D - WALL / 2]),
        ([WALL, H, 2 * D], [L + WALL / 2, H / 2, 0]),
        ([WALL, H, 2 * D], [-L - WALL / 2, H / 2, 0]),
        # dividing wall at x = 0 with the doorway z in [-1.5, -0.5], y in [0, 2.1]
        ([WALL, H, 0.5], [0, H / 2, -1.75]),
        ([WALL, H, 2.5], [0, H / 2, 0.75]),
        ([WALL, H - 2.1, 1.0], [0, 2.1 + (H - 2.1) / 2, -1.0]),
    ]
    scene = trimesh.Scene()
    for i, (ext, c) in enumerate(boxes):
        scene.add_geometry(_planar_uv_box(ext, c, tex), geom_name=f"part{i}")
    scene.export(str(path))
    return scene


PLATFORM_H = 2.0  # top of the solid platform in build_platform_room


def build_platform_room(path) -> trimesh.Scene:
    """A 10 x 6 m room (x in [-5, 5], z in [-3, 3]), 4.5 m high, with a solid 3 x 3 m platform
    (x in [1.5, 4.5], z in [-1.5, 1.5]) 2 m high standing on the floor: two floors (y = 0 and
    y = 2 are more than an agent height apart), and the platform top is an island of its own,
    smaller than the floor around it."""
    tex = _noise_texture(6)
    L, D, H = 5.0, 3.0, 4.5
    boxes = [
        ([2 * L + 2 * WALL, WALL, 2 * D + 2 * WALL], [0, -WALL / 2, 0]),  # floor
        ([2 * L + 2 * WALL, WALL, 2 * D + 2 * WALL], [0, H + WALL / 2, 0]),  # ceiling
        ([2 * L, H, WALL], [0, H / 2, D + WALL / 2]),
        ([2 * L, H, WALL], [0, H / 2, -D - WALL / 2]),
        ([WALL, H, 2 * D], [L + WALL / 2, H / 2, 0]),
        ([WALL, H, 2 * D], [-L - WALL / 2, H / 2, 0]),
        ([3.0, PLATFORM_H, 3.0], [3.0, PLATFORM_H / 2, 0.0]),  # the platform
    ]
    scene = trimesh.Scene()
    for i, (ext, c) in enumerate(boxes):
        scene.add_geometry(_planar_uv_box(ext, c, tex), geom_name=f"part{i}")
    scene.export(str(path))
    return scene


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def box_room(tmp_path_factory):
    path = tmp_path_factory.mktemp("box_room") / "box_room.glb"
    scene = build_box_room(path)
    return SceneDescription(scene_id="test-box-room", mesh_path=path), scene.to_geometry()


@pytest.fixture(scope="module")
def platform_room(tmp_path_factory):
    path = tmp_path_factory.mktemp("platform_room") / "platform_room.glb"
    scene = build_platform_room(path)
    return SceneDescription(scene_id="test-platform-room", mesh_path=path), scene.to_geometry()


@pytest.fixture(scope="module")
def two_rooms(tmp_path_factory):
    path = tmp_path_factory.mktemp("two_rooms") / "two_rooms.glb"
    scene = build_two_rooms(path)
    return SceneDescription(scene_id="test-two-rooms", mesh_path=path), scene.to_geometry()


@pytest.fixture(params=["coefficients", "per_pixel"])
def raster_shading(request, monkeypatch):
    """The rasteriser's two ways to shade (datagen.sim.raster.render's per_pixel): per-triangle
    coefficients (meshes up to RASTER_MAX_FACES) or per-pixel barycentrics (larger ones); a
    limit of 0 sends the small test meshes down the second."""
    from datagen.sim import raycast

    if request.param == "per_pixel":
        monkeypatch.setattr(raycast, "RASTER_MAX_FACES", 0)
    return request.param


_SIMS: dict = {}


def _room_sim(backend, box_room):
    key = (backend, str(box_room[0].mesh_path))
    if key not in _SIMS:
        _SIMS[key] = open_scene(box_room[0], backend=backend)
    return _SIMS[key]


@pytest.fixture(scope="module", autouse=True)
def _close_sims():
    yield
    for sim in _SIMS.values():
        sim.close()
    _SIMS.clear()


# ---------------------------------------------------------------- analytic depth
@pytest.mark.parametrize("backend", BACKENDS)
def test_depth_facing_wall_is_exact(backend, box_room):
    """Fronto-parallel wall at 3 m: every wall pixel's z-depth is 3 (z-depth, not ray length)."""
    sim = _room_sim(backend, box_room)
    W, H = 64, 48
    K = make_intrinsics(40.0, 40.0, (W - 1) / 2, (H - 1) / 2)
    cam2world = look_at([0.0, 1.25, 0.0], [0.0, 1.25, 1.0])
    rgb, depth = sim.render(K, W, H, cam2world)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    assert depth.shape == (H, W) and depth.dtype == np.float32
    # Rays within the wall's angular extent: |x| <= 2/3 and |y| <= 1.25/3 at z = 1.
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    on_wall = (np.abs(x) < 2 / 3 - 0.02) & (np.abs(y) < 1.25 / 3 - 0.02)
    assert on_wall.sum() > 0.5 * W * H
    np.testing.assert_allclose(depth[on_wall], ROOM_Z, atol=DEPTH_ATOL[backend])


@pytest.mark.parametrize("backend", BACKENDS)
def test_resolution_changes_between_renders(backend, box_room):
    """Consecutive renders at different sizes and fields of view (habitat fixes sensors at
    configuration time): each has its own shape and the analytic wall depth."""
    sim = _room_sim(backend, box_room)
    cam2world = look_at([0.0, 1.25, 0.0], [0.0, 1.25, 1.0])
    for W, H, f in [(128, 128, 80.0), (224, 224, 140.0), (96, 64, 40.0), (128, 128, 80.0)]:
        K = make_intrinsics(f, f, (W - 1) / 2, (H - 1) / 2)
        rgb, depth = sim.render(K, W, H, cam2world)
        assert rgb.shape == (H, W, 3) and depth.shape == (H, W)
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        on_wall = (np.abs(u - K[0, 2]) / f < 2 / 3 - 0.02) & (np.abs(v - K[1, 2]) / f < 1.25 / 3 - 0.02)
        assert on_wall.mean() > 0.2
        np.testing.assert_allclose(depth[on_wall], ROOM_Z, atol=DEPTH_ATOL[backend])


@pytest.mark.parametrize("backend", BACKENDS)
def test_depth_offcentre_pixel_on_floor(backend, box_room):
    """A camera 1.2 m above the floor looking along +z: pixel row v sees the floor at
    z = 1.2 fy / (v - cy); with an off-centre principal point and fx != fy."""
    sim = _room_sim(backend, box_room)
    W, H = 80, 60
    fx, fy, cx, cy = 50.0, 45.0, 0.3 * W, 0.35 * H
    if backend == "habitat":  # habitat's pinhole has square pixels and half-pixel principal points
        fy, cx, cy = fx, 24.0, 21.0
    K = make_intrinsics(fx, fy, cx, cy)
    h = 1.2
    cam2world = look_at([0.5, h, -2.0], [0.5, h, 0.0])
    rgb, depth = sim.render(K, W, H, cam2world)
    checked = 0
    for v in range(int(np.ceil(cy)) + 1, H):
        yv = (v - cy) / fy
        z = h / yv
        if z > 5.0 - 0.05:  # beyond the far wall (z_world = 3, camera at -2)
            continue
        for u in (3, int(cx) + 7, W - 4):
            xw = 0.5 - (u - cx) / fx * z  # camera x points to world -x here
            if abs(xw) < ROOM_X - 0.05:
                assert depth[v, u] == pytest.approx(z, abs=DEPTH_ATOL[backend]), (u, v)
                checked += 1
    assert checked > 20


@pytest.mark.parametrize("backend", BACKENDS)
def test_depth_offcentre_principal_point_on_wall(backend, box_room):
    """Principal point far off centre on a tilted-up view of the far wall: z-depth along the
    optical axis equals the plane intersection computed by hand for every pixel."""
    sim = _room_sim(backend, box_room)
    W, H = 60, 50
    K = make_intrinsics(35.0, 38.0, 12.0, 40.0) if backend == "builtin" else make_intrinsics(35.0, 35.0, 12.0, 40.0)
    eye = np.array([0.3, 1.0, 0.5])
    cam2world = look_at(eye, eye + [0.2, 0.25, 1.0])
    _, depth = sim.render(K, W, H, cam2world)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays_world = rays_cam @ cam2world[:3, :3].T
    t = (ROOM_Z - eye[2]) / rays_world[..., 2]  # plane z = 3; t is the z-depth (camera z = 1)
    hit = eye + t[..., None] * rays_world
    inside = (np.abs(hit[..., 0]) < ROOM_X - 0.05) & (hit[..., 1] > 0.05) & (hit[..., 1] < ROOM_H - 0.05)
    assert inside.sum() > 500
    np.testing.assert_allclose(depth[inside], t[inside], rtol=0, atol=DEPTH_ATOL[backend])


# ---------------------------------------------------------------- surface accuracy, reprojection
def _random_room_poses(n, rng):
    poses = []
    for _ in range(n):
        eye = rng.uniform([-1.5, 0.4, -2.5], [1.5, 2.1, 2.5])
        target = rng.uniform([-2, 0, -3], [2, 2.5, 3])
        if np.linalg.norm(target - eye) < 0.5 or abs((target - eye)[1]) > 0.95 * np.linalg.norm(target - eye):
            target = eye + [1.0, 0.1, 0.3]
        poses.append(look_at(eye, target))
    return poses


@pytest.mark.parametrize("backend", BACKENDS)
def test_unprojected_depth_lies_on_mesh(backend, box_room):
    """Unproject 224x224 renders with pose and K; points lie on the mesh (trimesh proximity)."""
    sim = _room_sim(backend, box_room)
    mesh = box_room[1]
    W = H = 224
    K = make_intrinsics(180.0, 180.0, 111.5, 111.5) if backend == "habitat" else make_intrinsics(190.0, 175.0, 100.3, 120.7)
    rng = np.random.default_rng(0)
    dists = []
    for cam2world in _random_room_poses(3, rng):
        _, depth = sim.render(K, W, H, cam2world)
        valid = depth > 0
        assert valid.mean() > 0.99  # a closed room: every ray hits something
        pts = depth_to_world_points(depth, K, cam2world)[valid]
        pts = pts[rng.choice(len(pts), 1500, replace=False)]
        _, d, _ = trimesh.proximity.closest_point(mesh, pts)
        dists.append(d)
    d = np.concatenate(dists)
    assert np.median(d) < 5e-3
    assert np.percentile(d, 99) < 2e-2


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_views_agree_after_reprojection(backend, box_room):
    """Points unprojected from view A, projected into view B, match B's depth (bilinear) and
    colour: the room is convex, so nothing seen by A is occluded in B."""
    sim = _room_sim(backend, box_room)
    W, H = 160, 120
    K = make_intrinsics(120.0, 120.0, 79.5, 59.5) if backend == "habitat" else make_intrinsics(120.0, 110.0, 75.0, 62.0)
    pose_a = look_at([-0.5, 1.3, -1.0], [0.8, 1.0, 3.0])
    pose_b = look_at([0.6, 1.5, -0.4], [0.2, 0.9, 3.0])
    rgb_a, depth_a = sim.render(K, W, H, pose_a)
    rgb_b, depth_b = sim.render(K, W, H, pose_b)
    pts = depth_to_world_points(depth_a, K, pose_a)[depth_a > 0]
    cols_a = rgb_a[depth_a > 0].astype(np.float64)
    uv, z = project_points(pts, K, pose_b)
    inb = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1.001) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1.001)
    assert inb.mean() > 0.5
    uv, z, cols_a = uv[inb], z[inb], cols_a[inb]
    x0, y0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ax, ay = uv[:, 0] - x0, uv[:, 1] - y0

    def bilinear(img):
        img = img.astype(np.float64)
        if img.ndim == 2:
            img = img[..., None]
        a = (1 - ax)[:, None]
        b = ax[:, None]
        top = img[y0, x0] * a + img[y0, x0 + 1] * b
        bot = img[y0 + 1, x0] * a + img[y0 + 1, x0 + 1] * b
        return top * (1 - ay)[:, None] + bot * ay[:, None]

    err = np.abs(bilinear(depth_b)[:, 0] - z)
    assert np.median(err) < 1e-3
    assert np.percentile(err, 95) < 1e-2  # bilinear across a wall corner is the only large error
    col_err = np.abs(bilinear(rgb_b) - cols_a).mean(axis=1)
    assert np.median(col_err) < 6.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_texture_orientation(backend, box_room):
    """The far wall's texture has its first rows on the ceiling side; the side wall's first
    columns at -z. Catches a V flip (row = (1 - v) * H) or a U flip."""
    sim = _room_sim(backend, box_room)
    W, H = 64, 64
    K = make_intrinsics(40.0, 40.0, 31.5, 31.5)
    rgb, _ = sim.render(K, W, H, look_at([0.0, 1.25, 0.0], [0.0, 1.25, 1.0]))
    # Wall spans rows cy +- 1.25 / 3 * fy: upper quarter of the image top colour, lower the bottom.
    np.testing.assert_array_equal(rgb[20, 32], TOP_COLOR)
    np.testing.assert_array_equal(rgb[44, 32], BOTTOM_COLOR)
    # Look at the x = +2 wall: camera right is world +z, where the texture's u > 0.5.
    rgb, _ = sim.render(K, W, H, look_at([0.0, 1.25, 0.0], [1.0, 1.25, 0.0]))
    np.testing.assert_array_equal(rgb[32, 10], LEFT_COLOR)
    np.testing.assert_array_equal(rgb[32, 54], RIGHT_COLOR)


@pytest.mark.parametrize("backend", BACKENDS)
def test_renders_are_deterministic(backend, box_room):
    sim = _room_sim(backend, box_room)
    K = make_intrinsics(100.0, 95.0, 50.0, 41.0) if backend == "builtin" else make_intrinsics(100.0, 100.0, 50.0, 41.0)
    pose = look_at([0.2, 1.1, -1.5], [-1.0, 0.7, 2.0])
    a = sim.render(K, 96, 80, pose)
    b = sim.render(make_intrinsics(60.0, 60.0, 20.0, 20.0), 40, 40, look_at([0, 1, 0], [1, 1, 1]))
    c = sim.render(K, 96, 80, pose)
    np.testing.assert_array_equal(a[0], c[0])
    np.testing.assert_array_equal(a[1], c[1])
    assert not np.array_equal(a[1][:40, :40], b[1])


def test_builtin_threads_match_single_thread(box_room):
    """Row bands rendered on two threads give the same image as one thread."""
    K = make_intrinsics(100.0, 95.0, 50.0, 41.0)
    pose = look_at([0.2, 1.1, -1.5], [-1.0, 0.7, 2.0])
    one = _room_sim("builtin", box_room).render(K, 96, 81, pose)
    with open_scene(box_room[0], backend="builtin", backend_options={"render_threads": 2}) as sim2:
        two = sim2.render(K, 96, 81, pose)
    np.testing.assert_array_equal(one[0], two[0])
    np.testing.assert_array_equal(one[1], two[1])


def test_nothing_hit_gives_zero_depth(tmp_path):
    """Rays that miss every triangle get depth 0 and black; a single quad in front is hit."""
    quad = _planar_uv_box([1.0, 1.0, 0.01], [0, 0, 2.0], _noise_texture(9))
    path = tmp_path / "quad.glb"
    trimesh.Scene(quad).export(str(path))
    with open_scene(SceneDescription("quad", path)) as sim:
        K = make_intrinsics(20.0, 20.0, 15.5, 15.5)
        rgb, depth = sim.render(K, 32, 32, np.eye(4))
    assert depth[15, 15] == pytest.approx(2.0 - 0.005, abs=1e-5)
    assert depth[0, 0] == 0 and not rgb[0, 0].any()
    assert 0.05 < (depth > 0).mean() < 0.5


def test_builtin_rejects_bad_camera(box_room):
    sim = _room_sim("builtin", box_room)
    with pytest.raises(SimulatorError, match="K"):
        sim.render(np.eye(2), 10, 10, np.eye(4))
    with pytest.raises(SimulatorError, match="rigid"):
        sim.render(make_intrinsics(10, 10, 5, 5), 10, 10, np.diag([1.0, 2.0, 1.0, 1.0]))


def test_builtin_untextured_materials(tmp_path, raster_shading):
    """Base-colour-only and vertex-coloured parts render their own colours."""
    a = trimesh.creation.box((1, 1, 0.1))
    a.apply_translation([-0.6, 0, 2])
    a.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(baseColorFactor=[200, 10, 10, 255]))
    b = trimesh.creation.box((1, 1, 0.1))
    b.apply_translation([0.6, 0, 2])
    b.visual.vertex_colors = [0, 255, 0, 255]
    path = tmp_path / "colors.glb"
    trimesh.Scene([a, b]).export(str(path))
    with open_scene(SceneDescription("colors", path)) as sim:
        rgb, depth = sim.render(make_intrinsics(30.0, 30.0, 31.5, 15.5), 64, 32, np.eye(4))
    np.testing.assert_array_equal(rgb[15, 18], [200, 10, 10])  # x = -0.6 m at z = 1.95
    np.testing.assert_array_equal(rgb[15, 45], [0, 255, 0])


def test_missing_mesh_is_a_clear_error(tmp_path):
    with pytest.raises(SimulatorError, match="not found"):
        open_scene(SceneDescription("nope", tmp_path / "missing.glb"))


# ---------------------------------------------------------------- navigation
@pytest.fixture(scope="module")
def nav_sim(request, two_rooms):
    sims = {}
    yield lambda backend: sims.setdefault(backend, open_scene(two_rooms[0], backend=backend, agent_radius=0.15,
                                                              agent_height=1.5, cell_size=0.05))
    for s in sims.values():
        s.close()


def _polyline_length(path):
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


@needs_nav
@pytest.mark.parametrize("backend", BACKENDS)
def test_navigable_samples_on_floor(backend, nav_sim):
    sim = nav_sim(backend)
    pts = sim.sample_navigable(200, np.random.default_rng(0))
    assert pts.shape == (200, 3)
    assert np.all(np.abs(pts[:, 1]) < NAV_Y_ATOL[backend])  # the floor is y = 0 (not the roof)
    assert np.all(np.abs(pts[:, 0]) <= 4.0) and np.all(np.abs(pts[:, 2]) <= 2.0)
    # none inside the dividing wall's footprint (x in [-0.05, 0.05] outside the doorway)
    in_wall = (np.abs(pts[:, 0]) < 0.05) & ~((pts[:, 2] > -1.5) & (pts[:, 2] < -0.5))
    assert not in_wall.any()
    assert all(sim.is_navigable(p) for p in pts[:20])
    assert sim.floor_height(pts[0] + [0, 1.0, 0]) == pytest.approx(0.0, abs=NAV_Y_ATOL[backend])


@needs_nav
@pytest.mark.parametrize("backend", BACKENDS)
def test_shortest_path_through_doorway(backend, nav_sim, two_rooms):
    sim = nav_sim(backend)
    mesh = two_rooms[1]
    a = sim.snap(np.array([-2.5, 0.0, 1.2]))
    b = sim.snap(np.array([2.5, 0.0, 1.2]))
    path = sim.shortest_path(a, b)
    assert path.ndim == 2 and path.shape[1] == 3 and len(path) >= 3
    np.testing.assert_allclose(path[0], a, atol=0.05)
    np.testing.assert_allclose(path[-1], b, atol=0.05)
    assert all(sim.is_navigable(p) for p in path)
    geo = sim.geodesic_distance(a, b)
    assert geo >= np.linalg.norm(b - a) - 1e-6
    assert geo == pytest.approx(_polyline_length(path), rel=1e-3, abs=1e-3)
    # The straight line is blocked, so the path detours via the doorway (z in [-1.5, -0.5]).
    crossing = path[np.argmin(np.abs(path[:, 0]))]
    assert -1.5 < crossing[2] < -0.5
    assert geo > np.linalg.norm(b - a) + 1.0
    # Clearance at agent height: segments between waypoints hit nothing at several heights.
    caster = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    for h in (0.3, 0.9, 1.4):
        o = path[:-1] + [0, h, 0]
        d = path[1:] - path[:-1]
        seg_len = np.linalg.norm(d, axis=1)
        keep = seg_len > 1e-6
        locs, ray_idx, _ = caster.intersects_location(o[keep], d[keep] / seg_len[keep, None])
        if len(locs):
            hit_t = np.linalg.norm(locs - o[keep][ray_idx], axis=1)
            assert np.all(hit_t > seg_len[keep][ray_idx] - 1e-6), f"path crosses a wall at height {h}"
    # And it keeps (roughly) the agent radius from the walls.
    dense = np.concatenate([np.linspace(p, q, 20) for p, q in zip(path[:-1], path[1:])]) + [0, 0.9, 0]
    _, dist, _ = trimesh.proximity.closest_point(mesh, dense)
    assert dist.min() > 0.15 - 0.05 - 1e-6


@needs_nav
@pytest.mark.parametrize("backend", BACKENDS)
def test_geodesic_properties_random_pairs(backend, nav_sim):
    sim = nav_sim(backend)
    rng = np.random.default_rng(3)
    pts = sim.sample_navigable(12, rng)
    for a, b in zip(pts[:6], pts[6:]):
        geo = sim.geodesic_distance(a, b)
        path = sim.shortest_path(a, b)
        assert np.isfinite(geo)
        assert geo >= np.linalg.norm(b - a) - 1e-6
        assert geo == pytest.approx(_polyline_length(path), rel=1e-3, abs=1e-3)


@needs_nav
@pytest.mark.parametrize("backend", BACKENDS)
def test_floors_and_main_island(backend, platform_room):
    """Floor heights, the floor index of points, and main-island sampling, against the scene's
    known layout: the floor (about 45 m^2 after erosion) is the main island, the 2 m platform
    (about 7 m^2) a second island and a second floor."""
    with open_scene(platform_room[0], backend=backend, agent_radius=0.15, agent_height=1.5, cell_size=0.05) as sim:
        np.testing.assert_allclose(sim.floor_heights(), [0.0, PLATFORM_H], atol=NAV_Y_ATOL[backend])
        on_floor, on_platform = np.array([-3.0, 0.0, 0.0]), np.array([3.0, PLATFORM_H, 0.0])
        assert sim.floor_index(on_floor) == 0 and sim.floor_index(on_platform) == 1
        assert sim.floor_index(on_floor + [0, 1.4, 0]) == 0  # a camera: the floor under it
        main = sim.sample_navigable(300, np.random.default_rng(0), main_island=True)
        anywhere = sim.sample_navigable(300, np.random.default_rng(1))
        assert main.shape == anywhere.shape == (300, 3)
        assert np.all(np.abs(main[:, 1]) < NAV_Y_ATOL[backend])
        on_top = np.abs(anywhere[:, 1] - PLATFORM_H) < NAV_Y_ATOL[backend]
        assert np.all(np.abs(anywhere[~on_top, 1]) < NAV_Y_ATOL[backend])  # nothing on the roof
        assert 0.05 < on_top.mean() < 0.3  # the platform's share of the navigable area
        assert all(np.isfinite(sim.geodesic_distance(main[0], p)) for p in main[:30])  # one island


@pytest.mark.parametrize("backend", BACKENDS)
def test_collision_mesh_is_the_scene_geometry(backend, platform_room):
    """The triangles a camera must keep clear of are the scene's: same bounds, same area."""
    desc, mesh = platform_room
    with open_scene(desc, backend=backend) as sim:
        vertices, faces = sim.collision_mesh()
    assert vertices.dtype == np.float32 and vertices.shape[1] == 3
    assert faces.dtype == np.int32 and faces.shape == (len(mesh.faces), 3)
    np.testing.assert_allclose([vertices.min(0), vertices.max(0)], mesh.bounds, atol=1e-5)
    tri = vertices[faces].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    assert area == pytest.approx(mesh.area, rel=1e-5)


def test_builtin_mipmaps_filter_distant_texture(tmp_path):
    """A one-texel black/white checker seen from far (32 texels per pixel) renders as its mean
    grey with mipmaps; without them single texels alias into black and white pixels."""
    from datagen.sim.raycast import RayCaster
    from datagen.sim.render_mesh import load_render_mesh

    checker = ((np.indices((256, 256)).sum(axis=0) % 2) * 255).astype(np.uint8)
    image = Image.fromarray(np.repeat(checker[..., None], 3, axis=2))
    wall = _planar_uv_box([8.0, 8.0, 0.01], [0, 0, 5.0], image)  # UV 1 unit = 1 m = 256 texels
    path = tmp_path / "checker.glb"
    trimesh.Scene(wall).export(str(path))
    mesh = load_render_mesh(path)
    K = make_intrinsics(40.0, 40.0, 15.5, 15.5)  # 5 m / 40 px = 0.125 m = 32 texels per pixel
    filtered, depth = RayCaster(mesh).render(K, 32, 32, np.eye(4))
    aliased, _ = RayCaster(mesh, mipmaps=False).render(K, 32, 32, np.eye(4))
    assert (depth > 0).all()
    assert np.abs(filtered.astype(float) - 127.5).max() < 3
    assert aliased.astype(float).std() > 25 and np.ptp(aliased) > 150  # moire between black and white


def _same_depth(depth, reference):
    """Pixels whose depth equals the reference's to float32 rounding (relative 1e-5, at least 1e-5 m)."""
    return np.abs(depth - reference) <= 1e-5 * np.maximum(reference, 1.0)


def _assert_renders_agree(rgb, depth, rgb_ref, depth_ref, min_same, hit_masks=True):
    """Two engines' renders of one view: the same depth on more than min_same of the pixels (the
    rest lie on edges between triangles), the same hit masks (unless hit_masks is False) and,
    where the depth agrees, colours equal on average to within half a level."""
    same = _same_depth(depth, depth_ref)
    assert same.mean() > min_same
    if hit_masks:
        assert ((depth > 0) == (depth_ref > 0)).mean() > 0.999
    assert np.abs(rgb.astype(int) - rgb_ref.astype(int))[same].mean() < 0.5


@pytest.mark.parametrize("scene", ["box_room", "two_rooms", "platform_room"])
def test_builtin_rasteriser_matches_ray_casting(scene, request, raster_shading):
    """The z-buffer rasteriser (the builtin default for small meshes) finds the surfaces Embree's
    rays find: the same depth to float32 rounding and the same colours, except where a pixel
    centre lies on an edge between two triangles; cameras inside the rooms, so triangles reach
    behind the camera; skew, fx != fy and an off-centre principal point."""
    from datagen.sim.raycast import RayCaster
    from datagen.sim.render_mesh import load_render_mesh

    mesh = load_render_mesh(request.getfixturevalue(scene)[0].mesh_path)
    raster, rays = RayCaster(mesh, engine="raster"), RayCaster(mesh, engine="packets")
    K = np.array([[150.0, 2.5, 80.3], [0.0, 140.0, 61.7], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(11)
    poses = _random_room_poses(4, rng) + [look_at([0.0, 1.2, 0.0], [0.0, -5.0, 0.1])]  # floor under the camera
    for cam2world in poses:
        rgb_r, depth_r = raster.render(K, 161, 121, cam2world)
        rgb_e, depth_e = rays.render(K, 161, 121, cam2world)
        _assert_renders_agree(rgb_r, depth_r, rgb_e, depth_e, min_same=0.999)
    raster.close()
    rays.close()


def test_builtin_auto_engine_follows_triangles_per_pixel(box_room, monkeypatch):
    """"auto" rasterises small meshes at any size and large ones at high resolution (where a
    ray caster's per-pixel cost exceeds the rasteriser's per-triangle cost), chosen per frame,
    each engine's structure built when a frame first needs it."""
    from datagen.sim import raycast
    from datagen.sim.render_mesh import load_render_mesh

    rays = "packets" if raycast.embree4.available() else "embreex"
    assert raycast.auto_engine(12_000, 64 * 64) == "raster"
    assert raycast.auto_engine(2_000_000, 224 * 224) == rays
    assert raycast.auto_engine(2_000_000, 518 * 392) == "raster"
    crossover = raycast.RASTER_FACES_PER_PIXEL * 224 * 224
    assert raycast.auto_engine(crossover, 224 * 224) == "raster"
    assert raycast.auto_engine(crossover + 1, 224 * 224) == rays
    mesh = load_render_mesh(box_room[0].mesh_path)
    # the box room stands in for a large mesh: rays at 48x48, the rasteriser at 96x96
    monkeypatch.setattr(raycast, "RASTER_MAX_FACES", 0)
    monkeypatch.setattr(raycast, "RASTER_FACES_PER_PIXEL", mesh.num_faces / (64 * 64))
    caster = raycast.RayCaster(mesh)
    assert caster.engine is None and caster._clusters is None
    pose = look_at([0.3, 1.2, -1.0], [0.0, 1.0, 3.0])
    _, small = caster.render(make_intrinsics(40.0, 40.0, 23.5, 23.5), 48, 48, pose)
    assert caster.engine == rays and caster._clusters is None
    _, large = caster.render(make_intrinsics(80.0, 80.0, 47.5, 47.5), 96, 96, pose)
    assert caster.engine == "raster" and caster._clusters is not None
    # the same surfaces: the 48x48 pixel centres are every other 96x96 pixel centre shifted by
    # half a pixel, so compare the image means of the depth instead
    assert abs(small.mean() - large.mean()) < 0.02 * large.mean()
    _, again = caster.render(make_intrinsics(40.0, 40.0, 23.5, 23.5), 48, 48, pose)
    assert caster.engine == rays and np.array_equal(again, small)
    caster.close()


def test_builtin_ray_engines_agree(box_room):
    """Embree 4 packets (the default) and embreex's single rays find the same surfaces: depth
    equal to float32 rounding except where a ray grazes an edge between two parts."""
    from datagen.sim import embree4
    from datagen.sim.raycast import RayCaster
    from datagen.sim.render_mesh import load_render_mesh

    if not embree4.available():
        pytest.skip("Embree 4 library not found next to embreex: only the single-ray engine exists here")
    mesh = load_render_mesh(box_room[0].mesh_path)
    packets, single = RayCaster(mesh, engine="packets"), RayCaster(mesh, engine="embreex")
    K = make_intrinsics(150.0, 140.0, 80.3, 61.7)
    for cam2world in _random_room_poses(3, np.random.default_rng(7)):
        rgb_p, depth_p = packets.render(K, 161, 121, cam2world)  # odd sizes: partial packets
        rgb_s, depth_s = single.render(K, 161, 121, cam2world)
        _assert_renders_agree(rgb_p, depth_p, rgb_s, depth_s, min_same=0.999, hit_masks=False)
    packets.close()
    single.close()


def test_builtin_bilinear_lookup_matches_float_reference():
    """The fixed-point bilinear lookup (6 sub-texel bits, datagen.sim.shading) equals textbook
    float bilinear filtering with wrap-around to within the colour change over 1/64 texel, on a
    texture of odd size and UVs outside [0, 1]."""
    from datagen.sim.render_mesh import pack_texels
    from datagen.sim.shading import sample_bilinear

    rng = np.random.default_rng(3)
    h, w = 7, 10
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    texels = pack_texels(image)
    errors = []
    for tu, tv in rng.uniform(-3.0, 3.0, (500, 2)):
        got = np.array(sample_bilinear(texels, 0, w, h, tu, tv))
        x = (tu % 1.0) * w - 0.5  # texel centres at half-integers, row 0 at v = 1
        y = ((1.0 - tv) % 1.0) * h - 0.5
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        ax, ay = x - x0, y - y0
        c = image.astype(float)
        ref = ((1 - ax) * (1 - ay) * c[y0 % h, x0 % w] + ax * (1 - ay) * c[y0 % h, (x0 + 1) % w]
               + (1 - ax) * ay * c[(y0 + 1) % h, x0 % w] + ax * ay * c[(y0 + 1) % h, (x0 + 1) % w])
        errors.append(np.abs(got - ref).max())
    # a weight is off by at most 1/64 in each direction: 2 * 255 / 64 at the very worst
    assert max(errors) <= 2 * 255 / 64 + 1e-9
    assert np.mean(errors) < 1.5


def test_builtin_texture_times_vertex_colour(tmp_path, raster_shading):
    """A textured primitive with glTF COLOR_0 (how baked lighting is stored) renders texture x
    colour / 255, by both engines: half-dark on one side, full on the other."""
    from datagen.sim.raycast import RayCaster
    from datagen.sim.render_mesh import KIND_TEXTURE_VERTEX_COLOR, load_render_mesh

    wall = _planar_uv_box([4.0, 4.0, 0.01], [0, 0, 2.0], _noise_texture(5))
    plain_path = tmp_path / "plain.glb"
    trimesh.Scene(wall.copy()).export(str(plain_path))
    light = np.where(wall.vertices[:, :1] < 0, [[128, 128, 128, 255]], [[255, 255, 255, 255]]).astype(np.uint8)
    wall.visual.vertex_attributes["color"] = light
    lit_path = tmp_path / "lit.glb"
    trimesh.Scene(wall).export(str(lit_path))
    lit_mesh = load_render_mesh(lit_path)
    assert KIND_TEXTURE_VERTEX_COLOR in lit_mesh.material_kind
    K = make_intrinsics(40.0, 40.0, 31.5, 31.5)
    for engine in ("raster", "packets"):
        plain, _ = RayCaster(load_render_mesh(plain_path), engine=engine).render(K, 64, 64, np.eye(4))
        rgb, depth = RayCaster(lit_mesh, engine=engine).render(K, 64, 64, np.eye(4))
        assert (depth > 0).all()
        # the colour ramps from 128 at x = -2 m to 255 at x = 2 m; the wall's front is at z = 1.995
        x = (np.arange(64) - 31.5) / 40.0 * 1.995
        scale = np.interp(x, [-2.0, 2.0], [128.0, 255.0]) / 255.0
        expect = plain.astype(float) * scale[None, :, None]
        assert np.abs(rgb.astype(float) - expect).max() <= 1.5, engine  # two roundings


def _subdivided_copy(src: Path, dst: Path, times: int) -> int:
    """src's scene with every textured part split `times` times (each triangle into 4, UVs
    interpolated), written to dst; returns the triangle count."""
    scene = trimesh.load(str(src), force="scene", process=False)
    for name, geom in list(scene.geometry.items()):
        v, f, uv = geom.vertices, geom.faces, geom.visual.uv
        for _ in range(times):
            v, f, attr = trimesh.remesh.subdivide(v, f, vertex_attributes={"uv": uv})
            uv = attr["uv"]
        scene.geometry[name] = trimesh.Trimesh(v, f, process=False, visual=trimesh.visual.TextureVisuals(
            uv=uv, material=geom.visual.material))
    scene.export(str(dst))
    return int(sum(len(g.faces) for g in scene.geometry.values()))


def test_builtin_rasteriser_culls_clusters_exactly(box_room, two_rooms, tmp_path):
    """On meshes of many small triangles (hundreds of culling clusters), the rasteriser still
    finds what Embree's rays find: neither the frustum culling nor the occlusion culling
    (clusters drawn nearest first, one hidden behind what is drawn is skipped) drops a visible
    triangle; both are exercised (the second room behind the dividing wall is hidden)."""
    from datagen.sim import raster
    from datagen.sim.raycast import RayCaster
    from datagen.sim.render_mesh import load_render_mesh

    K = np.array([[150.0, 2.5, 80.3], [0.0, 140.0, 61.7], [0.0, 0.0, 1.0]])
    close_to_wall = look_at([0.0, 1.2, 2.6], [0.3, 1.0, 4.0])  # 0.4 m from the z = 3 wall
    cases = [(box_room, _random_room_poses(3, np.random.default_rng(5)) + [close_to_wall]),
             # in the room x < 0, facing the dividing wall x = 0 beside and through the doorway
             (two_rooms, [look_at([-2.0, 1.2, 1.0], [2.0, 1.0, 0.8]), look_at([-3.0, 1.5, 0.5], [1.0, 1.2, -1.0])])]
    culled, hidden = [], []
    for (scene, _), poses in cases:
        path = tmp_path / f"{scene.scene_id}-dense.glb"
        n_faces = _subdivided_copy(scene.mesh_path, path, times=4)
        assert n_faces > 100 * raster.CLUSTER_SIZE
        mesh = load_render_mesh(path)
        rast, rays = RayCaster(mesh, engine="raster"), RayCaster(mesh, engine="packets")
        for cam2world in poses:
            rgb_r, depth_r = rast.render(K, 161, 121, cam2world)
            rgb_e, depth_e = rays.render(K, 161, 121, cam2world)
            _assert_renders_agree(rgb_r, depth_r, rgb_e, depth_e, min_same=0.995)
            cl = rast._clusters
            planes = raster.frustum_planes(np.ascontiguousarray(cam2world[:3, :3]),
                                           np.ascontiguousarray(cam2world[:3, 3]), 150.0, 140.0, 80.3, 61.7, 2.5,
                                           161, 0, 121)
            outside = np.array([raster._outside_frustum(cl.bounds, c, planes) for c in range(len(cl.bounds))])
            culled.append(outside.mean())
            hidden.append(1.0 - rast.clusters_drawn / (~outside).sum())
        rast.close()
        rays.close()
    assert max(culled) > 0.2  # the test exercises frustum culling at all
    assert max(hidden) > 0.2  # and occlusion culling


def test_builtin_occlusion_culling_keeps_what_is_in_front(tmp_path, raster_shading):
    """Depth complexity the room scenes lack: a ground plane of two big triangles (one cluster,
    nearest corner under the camera, so drawn first and covering every tile of the view) with
    spheres standing on it, one behind the other, and a rug lying on it. The front sphere's and
    the rug's tiles are all covered by the ground before they are drawn, yet they are in front of
    the ground there and must be drawn; the sphere wholly behind the other is skipped. Both
    against Embree's rays."""
    from datagen.sim.raycast import RayCaster
    from datagen.sim.render_mesh import load_render_mesh

    ground = trimesh.Trimesh([[-20, 0, -20], [20, 0, -20], [20, 0, 20], [-20, 0, 20]], [[0, 2, 1], [0, 3, 2]],
                             process=False)
    front = trimesh.creation.icosphere(subdivisions=3, radius=0.8)  # 1280 triangles: 20 clusters
    front.apply_translation([0.0, 0.8, 3.0])
    behind = trimesh.creation.icosphere(subdivisions=3, radius=0.15)
    behind.apply_translation([0.0, 0.15, 3.9])
    # a rug 1 cm high: the ground just behind it is only a little farther than the rug's clusters
    rug = trimesh.creation.box(extents=[1.5, 0.01, 1.5])
    for _ in range(4):
        rug = rug.subdivide()
    rug.apply_translation([1.4, 0.005, 4.0])
    scene = trimesh.Scene()
    for name, part, colour in [("ground", ground, [90, 160, 90, 255]), ("front", front, [200, 60, 60, 255]),
                               ("behind", behind, [60, 60, 200, 255]), ("rug", rug, [230, 230, 40, 255])]:
        part.visual = trimesh.visual.ColorVisuals(part, face_colors=np.tile(colour, (len(part.faces), 1)))
        scene.add_geometry(part, geom_name=name)
    path = tmp_path / "spheres.glb"
    scene.export(str(path))
    mesh = load_render_mesh(path)
    rast, rays = RayCaster(mesh, engine="raster"), RayCaster(mesh, engine="packets")
    K = make_intrinsics(120.0, 120.0, 63.5, 47.5)
    cam2world = look_at([0.0, 2.5, 0.0], [0.0, 0.4, 3.0])  # looking down: the ground fills the view
    rgb_r, depth_r = rast.render(K, 128, 96, cam2world)
    rgb_e, depth_e = rays.render(K, 128, 96, cam2world)
    assert (depth_e > 0).all()  # every tile is covered by the ground
    assert _same_depth(depth_r, depth_e).mean() > 0.995
    red = (rgb_e[..., 0] > 150) & (rgb_e[..., 1] < 100)
    assert red.mean() > 0.05 and (rgb_r[red] == rgb_e[red]).all()  # the front sphere is drawn
    yellow = (rgb_e[..., 0] > 150) & (rgb_e[..., 1] > 150)
    assert yellow.mean() > 0.02 and (rgb_r[yellow] == rgb_e[yellow]).all()  # and the rug
    assert not ((rgb_e[..., 2] > 150) & (rgb_e[..., 0] < 100)).any()  # the one behind it is hidden
    assert rast.clusters_drawn < len(rast._clusters.bounds) - 5  # and skipped (no frustum culls it)
    rast.close()
    rays.close()


def test_builtin_frustum_test_is_conservative():
    """A box the frustum test rejects has no point that projects inside the band in front of
    the camera (checked on random points of random boxes, against the pinhole projection); and
    it rejects exactly the boxes whose eight corners all lie outside one of the five
    half-spaces (z >= NEAR, and u, v within the band plus one pixel, written without the
    division), the rule the centre-and-extent form computes with less arithmetic."""
    from datagen.sim import raster

    rng = np.random.default_rng(8)
    fx, fy, cx, cy, skew, width, row0, row1 = 120.0, 110.0, 60.2, 45.1, 1.5, 121, 20, 70
    rejected = 0
    for _ in range(600):
        cam2world = look_at(rng.uniform(-1, 1, 3), rng.uniform(-3, 3, 3) + [0, 0, 0.01])
        rot, origin = np.ascontiguousarray(cam2world[:3, :3]), np.ascontiguousarray(cam2world[:3, 3])
        # boxes around the frustum's edges, near and far, some reaching behind the camera
        z = rng.uniform(-0.5, 3.0)
        centre = origin + rot @ np.array([rng.uniform(-1.5, 1.5) * abs(z), rng.uniform(-1.5, 1.5) * abs(z), z])
        half = rng.uniform(0.005, 0.5, 3)
        bounds = np.concatenate([centre - half, centre + half])[None]
        planes = raster.frustum_planes(rot, origin, fx, fy, cx, cy, skew, width, row0, row1)
        corners = np.array([[bounds[0, 3 * (k >> a & 1) + a] for a in range(3)] for k in range(8)])
        x, y, zc = ((corners - origin) @ rot).T
        su, sv = fx * x + skew * y, fy * y
        margins = np.stack([zc - raster.NEAR, su + (cx + 1) * zc, -su + (width - cx) * zc,
                            sv + (cy - row0 + 1) * zc, -sv + (row1 - cy) * zc])  # (5 half-spaces, 8 corners)
        if np.abs(margins.max(axis=1)).min() > 1e-9:  # away from ties
            assert raster._outside_frustum(bounds, 0, planes) == bool((margins.max(axis=1) < 0).any())
        if not raster._outside_frustum(bounds, 0, planes):
            continue
        rejected += 1
        pts = rng.uniform(bounds[0, :3], bounds[0, 3:], (2000, 3))
        cam = (pts - origin) @ rot  # R^T (p - o), row vectors
        front = cam[:, 2] > raster.NEAR
        x, y = cam[front, 0] / cam[front, 2], cam[front, 1] / cam[front, 2]
        u, v = fx * x + skew * y + cx, fy * y + cy
        inside = (u >= -0.5) & (u <= width - 0.5) & (v >= row0 - 0.5) & (v <= row1 - 0.5)
        assert not inside.any()
    assert rejected > 50


def test_builtin_mip_level_is_nearest_log2():
    """The division-free level choice equals the nearest level to log2 of the footprint in
    texels, clamped to the pyramid (away from the rounding boundaries)."""
    from datagen.sim.shading import mip_level_squared

    rng = np.random.default_rng(4)
    for texels in np.exp(rng.uniform(np.log(0.05), np.log(5000.0), 2000)):
        exact = np.log2(texels) + 0.5
        if abs(exact - round(exact)) < 1e-9:
            continue
        expect = int(np.clip(np.floor(exact), 0, 9))
        den = rng.uniform(0.01, 3.0)
        assert mip_level_squared(texels ** 4 * den, den, 9) == expect
