"""Scenes: the scene-description type shared by every source, the procedural generator and the
HM3D reader."""
from .base import SceneDescription

__all__ = ["SceneDescription"]
