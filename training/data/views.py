"""View sampling: which frames of a sequence form one training sample.

Most samples are video-like: an ordered subsequence whose consecutive strides are random and
never exceed the source's `max_interval`. With probability `unordered_prob` a sample is an
unordered subset drawn from a window the ordered sampler could also have spanned (so the views
still overlap), in shuffled order. Pure numpy, deterministic given the generator.
"""
from __future__ import annotations

import numpy as np


def ordered_views(num_frames: int, num_views: int, max_interval: int, rng: np.random.Generator) -> list[int]:
    """Increasing frame indices with strides in [1, s], s <= max_interval, all inside the sequence.

    The stride bound s is itself drawn per sample so both slow and fast camera motion appear."""
    _check(num_frames, num_views, max_interval)
    if num_views == 1:
        return [int(rng.integers(num_frames))]
    widest = min(max_interval, (num_frames - 1) // (num_views - 1))
    s_max = int(rng.integers(1, widest + 1))
    strides = rng.integers(1, s_max + 1, size=num_views - 1)
    span = int(strides.sum())
    start = int(rng.integers(0, num_frames - span))
    return [start] + (start + np.cumsum(strides)).astype(int).tolist()


def unordered_views(num_frames: int, num_views: int, max_interval: int, rng: np.random.Generator) -> list[int]:
    """`num_views` distinct frames from a random window of at most (num_views-1)*max_interval+1
    frames, in random order."""
    _check(num_frames, num_views, max_interval)
    window = min(num_frames, (num_views - 1) * max_interval + 1)
    start = int(rng.integers(0, num_frames - window + 1))
    chosen = start + rng.choice(window, size=num_views, replace=False)
    return chosen.astype(int).tolist()


def sample_views(num_frames: int, num_views: int, max_interval: int, unordered_prob: float,
                 rng: np.random.Generator) -> list[int]:
    """One sample's frame indices: unordered with probability `unordered_prob`, else ordered."""
    if unordered_prob > 0 and rng.random() < unordered_prob:
        return unordered_views(num_frames, num_views, max_interval, rng)
    return ordered_views(num_frames, num_views, max_interval, rng)


def _check(num_frames: int, num_views: int, max_interval: int) -> None:
    if num_views < 1 or max_interval < 1:
        raise ValueError(f"num_views ({num_views}) and max_interval ({max_interval}) must be >= 1")
    if num_frames < num_views:
        raise ValueError(f"a sequence of {num_frames} frames cannot give {num_views} distinct views")
