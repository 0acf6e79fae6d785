"""Navigation grid (datagen.sim.navigation, datagen.sim.heightfield) on box scenes built here.

Expected values are analytic (room areas eroded by the radius, shortest distances around an
inflated door jamb, floor heights of the boxes) or brute-force (triangle heights sampled densely).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from datagen.sim.base import NavSettings
from datagen.sim.floors import floor_index
from datagen.sim.heightfield import column_y_range
from datagen.sim.navigation import NavGrid, _links

CS = 0.05
WALL = 0.1
NAV = NavSettings(agent_height=1.5, agent_radius=0.1, agent_max_climb=0.2, agent_max_slope=30.0, cell_size=CS)


def box(extents, centre, rotate_z_deg: float = 0.0) -> trimesh.Trimesh:
    b = trimesh.creation.box(extents)
    if rotate_z_deg:
        b.apply_transform(trimesh.transformations.rotation_matrix(math.radians(rotate_z_deg), [0, 0, 1]))
    b.apply_translation(centre)
    return b


def scene(*boxes) -> trimesh.Trimesh:
    return trimesh.util.concatenate(list(boxes))


def room(lx, lz, height=2.5, x0=0.0, z0=0.0, y0=0.0, ceiling=True):
    """Floor x in [x0, x0+lx], z in [z0, z0+lz] at y0, four walls, and a ceiling slab."""
    cx, cz = x0 + lx / 2, z0 + lz / 2
    parts = [
        box([lx + 2 * WALL, WALL, lz + 2 * WALL], [cx, y0 - WALL / 2, cz]),
        box([WALL, height, lz], [x0 - WALL / 2, y0 + height / 2, cz]),
        box([WALL, height, lz], [x0 + lx + WALL / 2, y0 + height / 2, cz]),
        box([lx + 2 * WALL, height, WALL], [cx, y0 + height / 2, z0 - WALL / 2]),
        box([lx + 2 * WALL, height, WALL], [cx, y0 + height / 2, z0 + lz + WALL / 2]),
    ]
    if ceiling:
        parts.append(box([lx + 2 * WALL, WALL, lz + 2 * WALL], [cx, y0 + height + WALL / 2, cz]))
    return parts


def polyline_length(path):
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


def dense_segments(path, step=CS / 8):
    out = []
    for p, q in zip(path[:-1], path[1:]):
        n = max(2, int(np.ceil(np.linalg.norm(q - p) / step)) + 1)
        out.append(p + np.linspace(0, 1, n)[:, None] * (q - p))
    return np.concatenate(out)


def assert_path_valid(grid: NavGrid, path, mesh=None):
    assert path.ndim == 2 and path.shape[1] == 3 and len(path) >= 2
    assert all(grid.is_navigable(p) for p in path)
    assert all(grid.is_navigable(p) for p in dense_segments(path)), "a segment leaves the navigable cells"
    if mesh is not None:  # clears walls: no triangle between consecutive waypoints at body heights
        caster = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
        for h in (0.4, 0.9, 1.3):
            o = path[:-1] + [0, h, 0]
            d = path[1:] - path[:-1]
            seg = np.linalg.norm(d, axis=1)
            keep = seg > 1e-9
            locs, ray, _ = caster.intersects_location(o[keep], d[keep] / seg[keep, None], multiple_hits=False)
            if len(locs):
                t = np.linalg.norm(locs - o[keep][ray], axis=1)
                assert np.all(t > seg[keep][ray] - 1e-6), f"path crosses geometry at height {h}"


# ---------------------------------------------------------------- height field
def test_column_y_range_matches_dense_sampling():
    """Exact clipped y-range of random triangles in a cell against dense barycentric sampling."""
    rng = np.random.default_rng(0)
    tris = rng.uniform(-0.1, 0.15, size=(300, 3, 3))
    tris[:100, :, 1] = rng.uniform(0, 1, size=(100, 3))  # arbitrary slopes
    # vertical triangles (walls, seen edge-on from above): all three corners on one XZ line
    d = rng.normal(size=(100, 2))
    s = rng.uniform(-1.5, 1.5, size=(100, 2, 1))
    tris[100:200, 1:, [0, 2]] = tris[100:200, :1, [0, 2]] + s * 0.1 * d[:, None, :]
    x0 = np.zeros(len(tris))
    lo, hi = column_y_range(tris, x0, x0, CS)
    k = 400
    u, v = np.meshgrid(np.linspace(0, 1, k), np.linspace(0, 1, k))
    u, v = u.ravel(), v.ravel()
    inside_tri = u + v <= 1
    bary = np.stack([1 - u - v, u, v], axis=1)[inside_tri]
    misses = 0
    for i, t in enumerate(tris):
        pts = bary @ t
        inside = (pts[:, 0] >= 0) & (pts[:, 0] <= CS) & (pts[:, 2] >= 0) & (pts[:, 2] <= CS)
        if not inside.any():
            misses += lo[i] > hi[i]
            continue
        assert lo[i] <= pts[inside, 1].min() + 1e-9 and hi[i] >= pts[inside, 1].max() - 1e-9
        span = np.ptp(t[:, 1]) + 1e-3
        assert pts[inside, 1].min() - lo[i] < 0.02 * span and hi[i] - pts[inside, 1].max() < 0.02 * span
    assert misses > 0  # some triangles miss the cell and are reported as such


# ---------------------------------------------------------------- single room
@pytest.fixture(scope="module")
def single_room():
    mesh = scene(*room(4.0, 3.0))
    return mesh, NavGrid.from_mesh(mesh, NAV)


def test_single_room_area_is_eroded_floor(single_room):
    _, grid = single_room
    r = NAV.agent_radius
    expected = (4.0 - 2 * r) * (3.0 - 2 * r)
    # the eroded boundary is exact to half a cell either way
    assert grid.navigable_area == pytest.approx(expected, abs=2 * (4 + 3) * CS / 2)
    assert grid.num_islands == 1  # the ceiling slab's top is dropped (unroofed)
    assert grid.num_floors == 1 and grid.floor_heights[0] == pytest.approx(0.0, abs=1e-6)
    pts = grid.sample_navigable(500, np.random.default_rng(0))
    assert np.allclose(pts[:, 1], 0.0)
    assert pts[:, 0].min() >= r - CS and pts[:, 0].max() <= 4.0 - r + CS
    assert pts[:, 2].min() >= r - CS and pts[:, 2].max() <= 3.0 - r + CS
    assert grid.is_navigable([2.0, 0.0, 1.5]) and grid.is_navigable([2.0, 0.15, 1.5])
    assert not grid.is_navigable([2.0, 1.0, 1.5])  # a metre above the floor
    assert not grid.is_navigable([0.02, 0.0, 1.5])  # within the radius of the wall
    assert not grid.is_navigable([5.0, 0.0, 1.5])  # outside


def test_unroofed_islands_are_optional():
    mesh = scene(*room(3.0, 2.0))
    roofed = NavGrid.from_mesh(mesh, NAV)
    everything = NavGrid.from_mesh(mesh, NAV, keep_unroofed=True)
    assert everything.num_islands == roofed.num_islands + 1
    top = everything.sample_navigable(200, np.random.default_rng(1), island_index=0)
    assert np.allclose(top[:, 1], 2.5 + WALL)  # the ceiling slab's top is the larger island
    assert np.all(roofed.sample_navigable(200, np.random.default_rng(1))[:, 1] == 0.0)
    open_floor = NavGrid.from_mesh(box([2.0, WALL, 2.0], [0, -WALL / 2, 0]), NAV)  # nothing is roofed: kept
    assert open_floor.num_islands == 1
    # a scanned-style single-sided ceiling faces down: its back is not walkable, nothing to drop
    ceiling = trimesh.Trimesh([[-1, 2.5, -1], [1, 2.5, -1], [1, 2.5, 1], [-1, 2.5, 1]], [[0, 1, 2], [0, 2, 3]])
    assert ceiling.face_normals[0, 1] < 0
    under = NavGrid.from_mesh(scene(box([2.0, WALL, 2.0], [0, -WALL / 2, 0]), ceiling), NAV, keep_unroofed=True)
    assert under.num_islands == 1 and np.isfinite(under.ceiling).all()


def test_sample_navigable_is_deterministic(single_room):
    _, grid = single_room
    a = grid.sample_navigable(50, np.random.default_rng(7))
    b = grid.sample_navigable(50, np.random.default_rng(7))
    c = grid.sample_navigable(50, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert all(grid.is_navigable(p) for p in a)


def test_snap_and_floor_height(single_room):
    _, grid = single_room
    np.testing.assert_allclose(grid.snap([1.234, 0.1, 2.0]), [1.234, 0.0, 2.0])
    far = grid.snap([-3.0, 0.0, 1.5])  # outside: the nearest navigable cell, inside the room
    assert grid.is_navigable(far) and far[0] == pytest.approx(NAV.agent_radius, abs=2 * CS)
    assert grid.floor_height([2.0, 1.5, 1.0]) == pytest.approx(0.0, abs=1e-9)
    assert grid.floor_height([0.02, 1.5, 1.0]) == pytest.approx(0.0, abs=1e-9)  # next to the wall too
    with pytest.raises(ValueError, match="3D point"):
        grid.snap([1.0, 2.0])


# ---------------------------------------------------------------- doorway
DOOR = (-1.0, 0.0)  # doorway z range in the wall x = 0 (x in [-0.05, 0.05]), rooms z in [-2, 2]


@pytest.fixture(scope="module")
def doorway():
    parts = room(6.0, 4.0, x0=-3.0, z0=-2.0)
    parts += [
        box([WALL, 2.5, DOOR[0] + 2.0], [0, 1.25, (-2.0 + DOOR[0]) / 2]),
        box([WALL, 2.5, 2.0 - DOOR[1]], [0, 1.25, (DOOR[1] + 2.0) / 2]),
        box([WALL, 0.4, DOOR[1] - DOOR[0]], [0, 2.3, sum(DOOR) / 2]),  # lintel above a 2.1 m door
    ]
    mesh = scene(*parts)
    return mesh, NavGrid.from_mesh(mesh, NAV)


def _around_corner(p, centre, r, tangent_point):
    """Shortest length from p to tangent_point (on the circle) staying outside the disc."""
    d = np.linalg.norm(p - centre)
    phi = math.atan2(p[1] - centre[1], p[0] - centre[0])
    alpha = math.acos(r / d)
    t_ang = math.atan2(tangent_point[1] - centre[1], tangent_point[0] - centre[0])
    best = np.inf
    for s in (1, -1):
        a = phi + s * alpha
        arc = abs((t_ang - a + math.pi) % (2 * math.pi) - math.pi)
        best = min(best, math.sqrt(d * d - r * r) + r * arc)
    return best


def test_geodesic_through_doorway_matches_analytic(doorway):
    mesh, grid = doorway
    assert_links_recomputed(grid)
    r, h = NAV.agent_radius, WALL / 2
    a, b = np.array([-1.5, 0.0, 1.5]), np.array([1.5, 0.0, 1.5])
    path = grid.shortest_path(a, b)
    geo = grid.geodesic_distance(a, b)
    # Analytic: around the jamb corners (-h, 0) and (h, 0) inflated by the radius, in (x, z).
    c1, c2 = np.array([-h, DOOR[1]]), np.array([h, DOOR[1]])
    t1, t2 = c1 + [0, -r], c2 + [0, -r]
    analytic = _around_corner(a[[0, 2]], c1, r, t1) + 2 * h + _around_corner(b[[0, 2]], c2, r, t2)
    assert geo == pytest.approx(analytic, abs=2 * CS)
    assert geo == pytest.approx(polyline_length(path), rel=1e-9)
    np.testing.assert_allclose(path[0], a)
    np.testing.assert_allclose(path[-1], b)
    crossing = path[np.argmin(np.abs(path[:, 0]))]
    assert DOOR[0] + r - CS < crossing[2] < DOOR[1] - r + CS
    assert_path_valid(grid, path, mesh)


def test_random_paths_are_valid_and_consistent(doorway):
    mesh, grid = doorway
    pts = grid.sample_navigable(16, np.random.default_rng(5))
    for a, b in zip(pts[:8], pts[8:]):
        path = grid.shortest_path(a, b)
        geo = grid.geodesic_distance(a, b)
        assert np.isfinite(geo)
        assert geo >= np.linalg.norm(b - a) - 1e-9
        assert geo == pytest.approx(polyline_length(path), rel=1e-9)
        # string pulling never makes the path longer than the cell path it came from
        assert geo <= grid.grid_distance(a, b) + 2 * CS
        assert_path_valid(grid, path, mesh)
    assert grid.geodesic_distance(pts[0], pts[0]) == pytest.approx(0.0, abs=1e-12)


# ---------------------------------------------------------------- obstacles
def sheet(x, z0, z1, y0=0.0, y1=2.5, facing=1.0) -> trimesh.Trimesh:
    """A zero-thickness wall quad in the plane x = const (as in scanned meshes: no top face)."""
    v = np.array([[x, y0, z0], [x, y0, z1], [x, y1, z1], [x, y1, z0]])
    f = np.array([[0, 1, 2], [0, 2, 3]]) if facing > 0 else np.array([[0, 2, 1], [0, 3, 2]])
    return trimesh.Trimesh(v, f, process=False)


@pytest.mark.parametrize("x_wall", [0.013, 0.025])  # inside a cell; exactly on a cell border
def test_zero_thickness_wall_blocks(x_wall):
    """Vertical rays would never hit a wall sheet; column rasterisation must, wherever it lies."""
    parts = room(6.0, 4.0, x0=-3.0, z0=-2.0)
    parts += [sheet(x_wall, -2.0, DOOR[0]), sheet(x_wall, DOOR[1], 2.0, facing=-1)]
    mesh = scene(*parts)
    grid = NavGrid.from_mesh(mesh, NAV)
    a, b = [-1.5, 0.0, 1.5], [1.5, 0.0, 1.5]
    path = grid.shortest_path(a, b)
    crossing = path[np.argmin(np.abs(path[:, 0] - x_wall))]
    assert DOOR[0] < crossing[2] < DOOR[1]
    assert grid.geodesic_distance(a, b) > 3.0 + 1.0
    assert_path_valid(grid, path, mesh)
    # and no navigable cell within the radius (less half a cell) of the sheet outside the door
    pts = grid.positions
    near = (np.abs(pts[:, 0] - x_wall) < NAV.agent_radius - CS / 2) & ((pts[:, 2] < DOOR[0]) | (pts[:, 2] > DOOR[1]))
    assert not near.any()


def test_obstacle_between_climb_and_agent_height_blocks():
    # A corridor 1 m wide fully blocked by a 0.5 m high box: above max_climb, below agent_height.
    parts = room(6.0, 1.0)
    blocked = NavGrid.from_mesh(scene(*parts, box([0.4, 0.5, 1.0], [3.0, 0.25, 0.5])), NAV)
    kerb = NavGrid.from_mesh(scene(*parts, box([0.4, 0.15, 1.0], [3.0, 0.075, 0.5])), NAV)  # steppable
    a, b = [1.0, 0.0, 0.5], [5.0, 0.0, 0.5]
    assert blocked.geodesic_distance(a, b) == np.inf and len(blocked.shortest_path(a, b)) == 0
    assert not blocked.is_navigable([3.0, 0.0, 0.5])
    assert blocked.island_index([3.0, 0.5, 0.5]) not in (blocked.island_index(a), blocked.island_index(b))
    path = kerb.shortest_path(a, b)
    assert np.isfinite(kerb.geodesic_distance(a, b))
    assert path[:, 1].max() == pytest.approx(0.15, abs=1e-6)  # it walks over the kerb
    assert_path_valid(kerb, path)


def test_table_and_low_ceiling_block_the_floor_below():
    parts = room(5.0, 3.0)
    table = box([1.0, 0.04, 1.0], [2.5, 0.7, 1.5])  # a floating table top at 0.7 m
    grid = NavGrid.from_mesh(scene(*parts, table), NAV)
    assert_links_recomputed(grid)
    assert not grid.is_navigable([2.5, 0.0, 1.5])  # under the table: no headroom
    assert grid.is_navigable([2.5, 0.0, 0.5])
    path = grid.shortest_path([1.0, 0.0, 1.5], [4.0, 0.0, 1.5])
    assert polyline_length(path) > 3.0 + 0.1
    assert_path_valid(grid, path, grid_mesh := scene(*parts, table))
    # the table top is walkable but an island of its own
    assert grid.is_navigable([2.5, 0.72, 1.5]) and grid.island_index([2.5, 0.72, 1.5]) != grid.island_index([1, 0, 1])
    assert grid.geodesic_distance([1.0, 0.0, 1.5], [2.5, 0.72, 1.5]) == np.inf
    # a corridor under a 1.2 m beam across its width is cut; under a 1.8 m one it is not
    corridor = room(6.0, 1.0)
    low = NavGrid.from_mesh(scene(*corridor, box([0.5, 0.2, 1.0], [3.0, 1.2 + 0.1, 0.5])), NAV)
    high = NavGrid.from_mesh(scene(*corridor, box([0.5, 0.2, 1.0], [3.0, 1.8 + 0.1, 0.5])), NAV)
    a, b = [1.0, 0.0, 0.5], [5.0, 0.0, 0.5]
    assert low.geodesic_distance(a, b) == np.inf
    assert high.geodesic_distance(a, b) == pytest.approx(4.0, abs=1e-6)  # straight under the beam
    del grid_mesh


@pytest.mark.parametrize("angle, reachable", [(10.0, True), (40.0, False)])
def test_slope_limit(angle, reachable):
    """A platform 0.4 m high reached by a ramp: 10 deg is walkable, 40 deg is not (max 30 deg),
    although a 40 deg ramp rises only 0.04 m per cell, well under max_climb."""
    rise = 0.4
    run = rise / math.tan(math.radians(angle))
    parts = room(2.0 + run + 2.0, 1.2)
    platform = box([2.0, rise, 1.2], [2.0 + run + 1.0, rise / 2, 0.6])
    length = math.hypot(run, rise)
    ramp = box([length, 0.02, 1.2], [0, 0, 0], rotate_z_deg=angle)
    ramp.apply_translation([2.0 + run / 2, rise / 2 - 0.01 / math.cos(math.radians(angle)), 0.6])
    mesh = scene(*parts, platform, ramp)
    grid = NavGrid.from_mesh(mesh, NAV)
    a, b = [1.0, 0.0, 0.6], [2.0 + run + 1.0, rise, 0.6]
    geo = grid.geodesic_distance(a, b)
    if reachable:
        path = grid.shortest_path(a, b)
        assert geo == pytest.approx(polyline_length(path), rel=1e-9)
        assert path[-1, 1] == pytest.approx(rise, abs=1e-6)
        straight = 1.0 + length + 1.0
        assert straight - 0.05 <= geo <= straight + 2 * CS
        assert_path_valid(grid, path, mesh)
    else:
        assert geo == np.inf
        assert grid.is_navigable(b) and not grid.is_navigable([2.0 + run / 2, rise / 2, 0.6])


# ---------------------------------------------------------------- floors and stairs
def two_floors(step: float):
    """Floor 0 x in [0, 6], z in [0, 3]; floor 1 (top at 1.8 m) over x in [3, 6]; stairs along x
    from x = 0.6 to 3 (z in [0, 1.2]) with risers of `step`; a roof slab 2 m above floor 1."""
    top = 1.8
    n = int(round(top / step))
    tread = 2.4 / n
    parts = [box([6.2, WALL, 3.2], [3.0, -WALL / 2, 1.5]), box([3.0, WALL, 3.0], [4.5, top - WALL / 2, 1.5])]
    for k in range(1, n + 1):
        parts.append(box([tread, k * step, 1.2], [0.6 + (k - 0.5) * tread, k * step / 2, 0.6]))
    parts.append(box([6.2, WALL, 3.2], [3.0, top + 2.0 + WALL / 2, 1.5]))
    return scene(*parts)


@pytest.fixture(scope="module")
def stairs_ok():
    mesh = two_floors(0.15)
    return mesh, NavGrid.from_mesh(mesh, NAV)


def assert_links_recomputed(grid: NavGrid):
    """The links kept from the full walkable set equal links recomputed on the navigable cells."""
    again = _links(grid.grid, grid.col, grid.y, grid.ceiling, NAV.agent_max_climb, NAV.agent_height)
    np.testing.assert_array_equal(grid.neighbours, again)
    assert (grid.neighbours >= 0).sum() > 6 * grid.num_cells  # mostly interior cells: 8 links


def test_stairs_join_floors(stairs_ok):
    mesh, grid = stairs_ok
    assert_links_recomputed(grid)
    assert grid.num_floors == 2
    np.testing.assert_allclose(grid.floor_heights, [0.0, 1.8], atol=1e-6)
    a, b = np.array([1.0, 0.0, 2.5]), np.array([5.0, 1.8, 1.5])
    assert floor_index(a[1], grid.floor_heights) == 0 and floor_index(b[1], grid.floor_heights) == 1
    assert grid.floor_height(b + [0, 1.5, 0]) == pytest.approx(1.8)
    assert grid.floor_height([5.0, 1.0, 1.5]) == pytest.approx(0.0)  # below the upper floor
    assert grid.island_index(a) == grid.island_index(b)
    path = grid.shortest_path(a, b)
    assert path[0, 1] == pytest.approx(0.0) and path[-1, 1] == pytest.approx(1.8)
    assert np.all(np.diff(path[:, 1]) >= -1e-9)  # climbs, never jumps down
    geo = grid.geodesic_distance(a, b)
    assert geo == pytest.approx(polyline_length(path), rel=1e-9)
    assert geo > np.linalg.norm(b - a) + 1.0  # via the stairs, not straight up
    assert_path_valid(grid, path, mesh)


def test_steps_higher_than_max_climb_disconnect():
    grid = NavGrid.from_mesh(two_floors(0.3), NAV)
    a, b = [1.0, 0.0, 2.5], [5.0, 1.8, 1.5]
    assert grid.is_navigable(a) and grid.is_navigable(b)
    assert grid.geodesic_distance(a, b) == np.inf
    assert grid.shortest_path(a, b).shape == (0, 3)
    assert grid.island_index(a) != grid.island_index(b)


# ---------------------------------------------------------------- cache
def test_save_load_round_trip(stairs_ok, tmp_path):
    _, grid = stairs_ok
    path = tmp_path / "nav.npz"
    grid.save(path)
    again = NavGrid.load(path, NAV)
    np.testing.assert_array_equal(again.positions, grid.positions)
    np.testing.assert_array_equal(again.island, grid.island)
    np.testing.assert_array_equal(again.neighbours, grid.neighbours)
    np.testing.assert_array_equal(again.floor_heights, grid.floor_heights)
    a, b = [1.0, 0.0, 2.5], [5.0, 1.8, 1.5]
    np.testing.assert_array_equal(again.shortest_path(a, b), grid.shortest_path(a, b))
    np.testing.assert_array_equal(again.top_down_image(), grid.top_down_image())
    with pytest.raises(ValueError, match="built with"):
        NavGrid.load(path, NavSettings(agent_radius=0.2))
    bad = tmp_path / "bad.npz"
    np.savez(bad, something=np.zeros(2))
    with pytest.raises(ValueError, match="bad.npz.*not a navigation grid"):
        NavGrid.load(bad)
    text = tmp_path / "text.npz"
    text.write_text("hello")
    with pytest.raises(ValueError, match="text.npz.*unreadable"):
        NavGrid.load(text)


def test_top_down_image(stairs_ok):
    _, grid = stairs_ok
    imgs = [grid.top_down_image(floor_index=i) for i in range(grid.num_floors)]
    assert imgs[0].shape == (grid.grid.nz, grid.grid.nx) and imgs[0].dtype == np.uint8
    assert set(np.unique(imgs[0])) <= {0, 128, 255}
    # every navigable cell is white in the image of its floor, at its (x, z)
    ix, iz = grid.grid.cell_of(grid.positions[:, 0], grid.positions[:, 2])
    floor = floor_index(grid.positions[:, 1], grid.floor_heights)
    for i, img in enumerate(imgs):
        expected = np.zeros_like(img, dtype=bool)
        expected[iz[floor == i], ix[floor == i]] = True
        np.testing.assert_array_equal(img == 255, expected)
    # Floor 1 at 1.8 m: its edges run through cell centres, so the cells kept (centres at least
    # the radius inside) cover (3 - 2r + cs)^2, plus the top step (0.2 x 1 m) and the 0.1 m strip
    # where floor and step meet (not eroded: no edge there).
    upper = np.isclose(grid.y, 1.8).sum() * CS**2
    assert upper == pytest.approx((3.0 - 2 * NAV.agent_radius + CS) ** 2 + 0.2 + 0.1, abs=0.1)


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="no triangles"):
        NavGrid.from_mesh(trimesh.Trimesh(), NAV)
    with pytest.raises(ValueError, match="cell_size"):
        NavGrid.from_mesh(box([1, 1, 1], [0, 0, 0]), NavSettings(cell_size=0.0))
    with pytest.raises(ValueError, match="too large for this cell size"):
        NavGrid.from_mesh(box([2000.0, 0.1, 2000.0], [0, 0, 0]), NAV)
    with pytest.raises(ValueError, match="non-finite"):
        NavGrid.from_mesh(trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 0, np.nan]], [[0, 1, 2]], process=False), NAV)


def test_scene_input_equals_concatenated_mesh():
    parts = room(2.0, 2.0)
    from_scene = NavGrid.from_mesh(trimesh.Scene(parts), NAV)
    from_mesh = NavGrid.from_mesh(scene(*parts), NAV)
    np.testing.assert_array_equal(from_scene.positions, from_mesh.positions)
