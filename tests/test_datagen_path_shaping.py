"""datagen.path_shaping on a U-shaped room built here: the shaped path keeps its distance from
the walls (measured against the mesh by exact closest-point search, not by the rays the shaper
uses), stays navigable, turns wide round the partition, and does not end facing a wall."""
import numpy as np
import pytest
import trimesh

from datagen.path_shaping import WallDistance, shape_path
from datagen.scenes.base import SceneDescription
from datagen.sim import open_scene

T = 0.1  # wall thickness


def _box(lo, hi):
    b = trimesh.creation.box(np.subtract(hi, lo))
    b.apply_translation(np.add(lo, hi) / 2)
    return b


@pytest.fixture(scope="module")
def u_room(tmp_path_factory):
    """A 6 x 4 m room (floor y = 0, walls 2.5 m) split by a partition at x = 3 from the south
    wall to z = 2.8: walking from the west half to the east half goes round its end through a
    1.2 m gap."""
    parts = [_box([-T, -T, -T], [6 + T, 0, 4 + T]),  # floor slab
             _box([-T, 0, -T], [0, 2.5, 4 + T]), _box([6, 0, -T], [6 + T, 2.5, 4 + T]),
             _box([0, 0, -T], [6, 2.5, 0]), _box([0, 0, 4], [6, 2.5, 4 + T]),
             _box([3 - T / 2, 0, 0], [3 + T / 2, 2.5, 2.8])]  # the partition
    mesh = trimesh.util.concatenate(parts)
    path = tmp_path_factory.mktemp("u_room") / "u_room.glb"
    mesh.export(path)
    with open_scene(SceneDescription("u_room", path), backend="builtin", agent_radius=0.1) as sim:
        yield sim, trimesh.util.concatenate(parts[1:])  # the walls: what a walker keeps clear of


def _mesh_clearance(mesh, pts):
    """Exact clearance: distance from the floor points raised to knee, table and camera height
    to the nearest wall triangle."""
    out = []
    for h in (0.35, 0.9, 1.4):
        out.append(trimesh.proximity.closest_point(mesh, pts + [0, h, 0])[1])
    return np.min(out, axis=0)


def _dense(pts, step=0.02):
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + np.outer(np.arange(1, n + 1) / n, b - a))
    return np.concatenate(out)


def test_shaped_path_keeps_its_distance_from_walls_and_stays_navigable(u_room):
    sim, mesh = u_room
    start, goal = sim.snap(np.array([1.5, 0.0, 1.0])), sim.snap(np.array([4.5, 0.0, 1.0]))
    planned = np.asarray(sim.shortest_path(start, goal))
    walls = WallDistance.for_simulator(sim)
    shaped = shape_path(planned, sim, walls, target_clearance_m=0.4, end_free_view_m=0.0)
    assert shaped.shaped and shaped.trimmed_end_m == 0.0
    before = _mesh_clearance(mesh, _dense(planned))
    after = _mesh_clearance(mesh, _dense(shaped.points))
    assert before.min() < 0.2  # the planner's path grazes the partition's end
    # the target 0.4 at the path's points, less what 32 horizontal rays can miss of a convex
    # wall end (a few cm); between them, less the chord of a 0.25 m segment round the end (2 cm)
    assert _mesh_clearance(mesh, shaped.points).min() > 0.35 and after.min() > 0.32
    # the ends stay where they were (they are in the open already)
    assert np.linalg.norm(shaped.points[0] - start) < 0.05 and np.linalg.norm(shaped.points[-1] - goal) < 0.05
    # every point of the shaped path is navigable (checked densely, through the simulator)
    assert all(sim.is_navigable(p) for p in _dense(shaped.points, 0.05))
    # it goes round the partition's end (z = 2.8) with room to spare, not through it
    at_partition = np.abs(shaped.points[:, 0] - 3.0) < 0.05
    assert at_partition.any() and shaped.points[at_partition, 2].min() > 2.8 + 0.34
    # the ray estimate agrees with the exact distance: a lower bound for walls (planes), a few
    # cm over it next to a wall end
    wd = walls.clearance(_dense(planned, 0.1))
    exact = _mesh_clearance(mesh, _dense(planned, 0.1))
    assert np.all(wd >= 0.95 * exact - 1e-4) and np.all(wd <= exact + 0.04)
    assert np.mean(wd <= exact + 1e-4) > 0.8


def test_path_ending_at_a_wall_is_cut_back_until_the_view_is_free(u_room):
    sim, mesh = u_room
    start, goal = sim.snap(np.array([1.5, 0.0, 1.0])), sim.snap(np.array([4.5, 0.0, 0.3]))
    planned = np.asarray(sim.shortest_path(start, goal))
    walls = WallDistance.for_simulator(sim)
    shaped = shape_path(planned, sim, walls, end_free_view_m=1.0, max_trim_m=2.0)
    assert 0.3 < shaped.trimmed_end_m < 2.0
    length = lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum()  # noqa: E731
    full = shape_path(planned, sim, walls, end_free_view_m=0.0)
    assert length(shaped.points) == pytest.approx(length(full.points) - shaped.trimmed_end_m, abs=0.05)
    # the last view, along the final 1 m of path at camera height, has 1 m free (exact ray);
    # without the trim the end faces the south wall (the end point itself is pushed to 0.4 m)
    assert _end_view(mesh, shaped.points) >= 1.0 - 1e-6
    assert _end_view(mesh, full.points) < 0.7


def _end_view(mesh, pts):
    """Distance from the camera (1.4 m above the last point) to the mesh along the direction of
    the path's last metre, by trimesh's ray test."""
    cum = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    back = pts[np.searchsorted(cum, cum[-1] - 1.0)]
    d = pts[-1] - back
    d[1] = 0
    d /= np.linalg.norm(d)
    eye = pts[-1] + [0, 1.4, 0]
    hits, _, _ = mesh.ray.intersects_location([eye], [d])
    return np.linalg.norm(hits - eye, axis=1).min()
