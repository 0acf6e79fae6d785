"""A scene without a navigable floor is a property of the scene (`NoNavigableArea`, a permanent
skip for the generator), not a failure to retry."""
import numpy as np
import pytest
import trimesh

from datagen.scenes.base import SceneDescription
from datagen.sim import NoNavigableArea, SimulatorError, open_scene


def test_builtin_scene_without_floor_raises_no_navigable_area(tmp_path):
    wall = trimesh.creation.box([0.1, 2.5, 3.0])  # a lone wall: nothing to stand on
    wall.apply_translation([0, 1.25, 0])
    path = tmp_path / "wall.glb"
    trimesh.Scene([wall]).export(path)
    with open_scene(SceneDescription("wall", path), backend="builtin") as sim:
        with pytest.raises(NoNavigableArea, match="no navigable area"):
            sim.sample_navigable(2, np.random.default_rng(0))
    assert issubclass(NoNavigableArea, SimulatorError)
