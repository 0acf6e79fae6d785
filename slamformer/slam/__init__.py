"""Streaming SLAM with SLAM-Former: the runner (`SLAM`), keyframe test, KV pruning, inputs
and outputs, and the CLI (`python -m slamformer.slam`). See OFFICIAL_SLAM.md for the published
behaviour this follows. Imports torch and the model; never `datagen` or `training`.
"""
from slamformer.slam.config import SLAMConfig
from slamformer.slam.runner import SLAM, FrameInfo, InputError, SLAMResult

__all__ = ["SLAM", "SLAMConfig", "SLAMResult", "FrameInfo", "InputError"]
