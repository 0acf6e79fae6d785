"""The epoch plan: which samples an epoch holds, in which order, split across ranks, in batches.

Everything here is a pure function of (config, sequence records, seed, epoch), so every rank
and every DataLoader worker computes the same plan without talking to each other:

1. `epoch_plan`: per source, its count of draws (a source's `samples_per_epoch`, or its share of
   `DataConfig.samples_per_epoch` drawn multinomially by `weight`); each draw picks a sequence
   (cycling through a shuffled order of the source's sequences, so sequences are used evenly),
   its frames (`views.sample_views`) and a per-sample augmentation seed. The draws are then
   shuffled together and numbered: `plan_index` is the draw's identity within the epoch.
2. `rank_batches`: the plan is cut into global batches of `batch_size * world_size` (the
   remainder is dropped, so every rank runs the same number of steps: a defined epoch length);
   rank r takes the r-th slice of each. Each global batch's resolution is drawn from
   (seed, epoch, global batch index), so all ranks of one step agree.
DataLoader workers then each take whole batches (map-style indices), so no draw is read twice.
Numpy only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .augment import choose_resolution
from .config import BucketConfig, DataConfig
from .views import sample_views

# Fixed stream tags so the plan, the buckets and the augmentation draw independent streams.
_PLAN, _SEQ, _BUCKET = 0x5EED, 0x5E9, 0xB0C


@dataclass(frozen=True)
class Draw:
    """One sample of the epoch: views `frames` of sequence `sequence` (an index into the
    source's records) of source `source` (an index into `DataConfig.sources`)."""

    plan_index: int
    source: int
    sequence: int
    frames: tuple[int, ...]
    aug_seed: int


@dataclass(frozen=True)
class BatchPlan:
    """One rank's batch: its position, its resolution (W, H) and its draws."""

    # The training step it belongs to: every rank has the same number of batches, so this is
    # also the batch's position in each rank's epoch.
    global_index: int
    size: tuple[int, int]
    draws: tuple[Draw, ...]


def expected_source_counts(cfg: DataConfig) -> np.ndarray:
    """Expected draws per source in one epoch: a source's `samples_per_epoch` where set, and
    `data.samples_per_epoch` shared by weight among the others."""
    expected = np.array([max(s.samples_per_epoch, 0) for s in cfg.sources], dtype=np.float64)
    weighted = [i for i, s in enumerate(cfg.sources) if s.samples_per_epoch <= 0]
    if weighted:
        w = np.array([cfg.sources[i].weight for i in weighted], dtype=np.float64)
        if cfg.samples_per_epoch <= 0:
            raise ValueError(f"sources {[cfg.sources[i].name for i in weighted]} give a weight but "
                             "data.samples_per_epoch is 0: set it (the number of weighted draws per epoch)")
        if (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"sources {[cfg.sources[i].name for i in weighted]}: weights must be >= 0 with a positive sum")
        expected[weighted] = cfg.samples_per_epoch * w / w.sum()
    return expected


def source_counts(cfg: DataConfig, rng: np.random.Generator) -> list[int]:
    """Draws per source for one epoch: fixed counts as given, the weighted share drawn
    multinomially around its expectation."""
    expected = expected_source_counts(cfg)
    counts = [int(s.samples_per_epoch) if s.samples_per_epoch > 0 else 0 for s in cfg.sources]
    weighted = [i for i, s in enumerate(cfg.sources) if s.samples_per_epoch <= 0]
    if weighted:
        share = expected[weighted]
        for i, c in zip(weighted, rng.multinomial(cfg.samples_per_epoch, share / share.sum())):
            counts[i] = int(c)
    return counts


def epoch_plan(cfg: DataConfig, records: list[list], seed: int, epoch: int) -> list[Draw]:
    """All draws of epoch `epoch`, shuffled; `records[i]` are source i's `SequenceRecord`s."""
    if len(records) != len(cfg.sources):
        raise ValueError(f"{len(records)} record lists for {len(cfg.sources)} sources")
    counts = source_counts(cfg, np.random.default_rng([seed, epoch, _PLAN]))
    raw: list[tuple[int, int, tuple[int, ...], int]] = []
    for si, (src, recs, count) in enumerate(zip(cfg.sources, records, counts)):
        # One stream per source: adding a source leaves the other sources' draws unchanged.
        rng = np.random.default_rng([seed, epoch, _SEQ, si])
        reps = -(-count // len(recs)) if count else 0
        order = np.concatenate([rng.permutation(len(recs)) for _ in range(reps)]) if reps else np.zeros(0, int)
        for q in order[:count]:
            frames = sample_views(recs[q].num_frames, src.num_views, src.max_interval, src.unordered_prob, rng)
            raw.append((si, int(q), tuple(frames), int(rng.integers(2**63 - 1))))
    perm = np.random.default_rng([seed, epoch, _PLAN, 1]).permutation(len(raw))
    return [Draw(i, *raw[j]) for i, j in enumerate(perm)]


def num_batches(plan_length: int, batch_size: int, world_size: int) -> int:
    """Batches per rank in an epoch (the incomplete last global batch is dropped)."""
    return plan_length // (batch_size * world_size)


def batch_resolution(buckets: BucketConfig, seed: int, epoch: int, global_index: int) -> tuple[int, int]:
    return choose_resolution(buckets.resolutions, buckets.weights, np.random.default_rng([seed, epoch, _BUCKET, global_index]))


def rank_batches(plan: list[Draw], buckets: BucketConfig, batch_size: int, rank: int, world_size: int,
                 seed: int, epoch: int) -> list[BatchPlan]:
    """Rank `rank`'s batches of the epoch, in order."""
    if not 0 <= rank < world_size or batch_size < 1:
        raise ValueError(f"bad rank {rank} / world_size {world_size} / batch_size {batch_size}")
    gb = batch_size * world_size
    out = []
    for g in range(num_batches(len(plan), batch_size, world_size)):
        lo = g * gb + rank * batch_size
        out.append(BatchPlan(g, batch_resolution(buckets, seed, epoch, g), tuple(plan[lo:lo + batch_size])))
    return out
