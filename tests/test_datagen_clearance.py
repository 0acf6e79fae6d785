"""Camera clearance: a lower bound on the distance to geometry, from the builtin simulator's
collision mesh or from the scene file's triangles alone (what the habitat backend gives)."""
import numpy as np
import pytest
import trimesh

from datagen.clearance import ClearanceChecker
from datagen.scenes.base import SceneDescription
from datagen.sim import open_scene
from datagen.sim.scene_geometry import load_scene_geometry


@pytest.fixture
def room_glb(tmp_path):
    # A closed 4 x 3 x 2.5 m box room (inward-facing walls) plus a table-sized block.
    room = trimesh.creation.box([4.0, 2.5, 3.0])
    room.invert()
    room.apply_translation([0, 1.25, 0])
    block = trimesh.creation.box([0.8, 0.7, 0.6])
    block.apply_translation([1.0, 0.35, 0.5])
    path = tmp_path / "room.glb"
    trimesh.Scene([room, block]).export(path)
    return path, block


def test_file_and_simulator_meshes_agree_and_bound_the_true_distance(room_glb):
    path, block = room_glb
    from_file = ClearanceChecker(*load_scene_geometry(path))
    with open_scene(SceneDescription("room", path), backend="builtin") as sim:
        from_sim = ClearanceChecker.for_simulator(sim)
    rng = np.random.default_rng(0)
    points = rng.uniform([-1.8, 0.2, -1.3], [1.8, 2.3, 1.3], size=(60, 3))
    # The guarantee is for planes (walls, floor, ceiling): keep points whose nearest geometry is
    # a wall of the room by a margin, so its analytic distance is the true clearance.
    to_walls = np.min(np.stack([points[:, 0] + 2, 2 - points[:, 0], points[:, 1], 2.5 - points[:, 1],
                                points[:, 2] + 1.5, 1.5 - points[:, 2]]), axis=0)
    to_block = trimesh.proximity.closest_point(block, points)[1]
    planar = to_walls < to_block - 0.05
    assert planar.sum() >= 20
    for p, d in zip(points[planar], to_walls[planar]):
        c_file, c_sim = from_file(p), from_sim(p)
        assert c_file == pytest.approx(c_sim, abs=1e-6)
        assert 0.8 * d <= c_file <= d + 1e-5  # a lower bound, and not a loose one
    assert from_file(np.array([1.0, 0.35, 0.5])) == 0.0  # inside the block


def test_unreadable_file_is_named(tmp_path):
    bad = tmp_path / "broken.glb"
    bad.write_bytes(b"glTF but not really")
    with pytest.raises(ValueError, match="broken.glb"):
        load_scene_geometry(bad)
