"""Simulators behind one interface: the builtin CPU backend (trimesh + Embree ray casting) and
the habitat-sim backend.

    sim = datagen.sim.open_scene(scene, backend="builtin", agent_radius=0.18)
    rgb, depth = sim.render(K, width, height, cam2world)   # OpenCV cam2world, z-depth metres
"""
from .base import NavSettings, NoNavigableArea, Simulator, SimulatorError, open_scene

__all__ = ["NavSettings", "NoNavigableArea", "Simulator", "SimulatorError", "open_scene"]
