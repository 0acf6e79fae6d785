"""The keyframe test (demo.py:149-200): a 2-frame full-attention pass on (last keyframe,
frame) gives two camera-to-world poses P0, P1 in that pass's own (learnt) scale; the frame is a
keyframe iff the distance between the two camera centres exceeds tau, or (optional, off by
default as published) their relative rotation exceeds `rotation_deg`.

Departure from the published test (defect 6 in OFFICIAL_SLAM.md): it compares the translation
columns of the world-to-camera matrices, which is the camera baseline only when P0 is near the
identity; this compares camera centres, the baseline in any case (equal when P0 = I).
Imports only torch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class KeyframeDecision:
    is_keyframe: bool
    distance: float          # camera-centre distance in the pair pass's scale
    rotation_deg: float      # relative rotation angle
    relative_pose: torch.Tensor  # (4, 4) float64: frame's pose in the last keyframe's camera frame


def decide(pose_keyframe: torch.Tensor, pose_frame: torch.Tensor, tau: float, rotation_deg: float = 0.0) -> KeyframeDecision:
    """pose_keyframe, pose_frame: (4, 4) cam2world of one pair pass."""
    P0, P1 = pose_keyframe.double().cpu(), pose_frame.double().cpu()
    relative = torch.linalg.solve(P0, P1)  # inv(P0) @ P1
    distance = float((P1[:3, 3] - P0[:3, 3]).norm())
    cos = float(((torch.trace(relative[:3, :3]) - 1.0) / 2.0).clamp(-1.0, 1.0))
    angle = math.degrees(math.acos(cos))
    is_kf = distance > tau or (rotation_deg > 0 and angle >= rotation_deg - 1e-9)
    return KeyframeDecision(bool(is_kf), distance, angle, relative)
