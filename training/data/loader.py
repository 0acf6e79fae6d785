"""Torch DataLoaders over the shard sources, ready for the trainer.

    loader = build_train_loader(cfg.data, rank=acc.process_index, world_size=acc.num_processes,
                                epoch=e, batch_size=B, num_workers=W, seed=S)
    for batch in loader: ...            # dict, see `collate`
    state = loader.state_dict()         # {"epoch", "batches_consumed", ...}: save with the checkpoint
    loader.load_state_dict(state)       # then iterating yields batch k, k+1, ... of the same epoch

`build_train_loader` is the random-access path (dataset folders): exact epochs, disjoint draws
across ranks and workers, exact resume. Do NOT pass it through `accelerator.prepare`: it already
shards by rank, and preparing would shard again. `build_stream_loader` streams any URL
webdataset opens (e.g. `pipe:` commands for object storage) through webdataset stages; it has a
defined length but no exact resume (a stream cannot seek).
With workers, the calling process's OpenCV is set to one thread (its pool does not survive
fork). Must not import the model.
"""
from __future__ import annotations

import logging
from typing import Any, Iterator

import cv2
import numpy as np
import torch
import webdataset as wds
from torch.utils.data import DataLoader, Dataset, IterableDataset, get_worker_info

from datagen.shards import read_manifest, shard_paths

from .augment import VIEW_ARRAYS, allocate_views, augment_views, choose_resolution
from .config import DataConfig, SourceConfig, check_data_config
from .mixing import BatchPlan, epoch_plan, expected_source_counts, num_batches, rank_batches
from .reader import (BadFrameBudget, SequenceRecord, ShardReader, decode_view_sets, group_sequences, index_shards, index_source,
                     resolve_metric, sample_view_sets)

log = logging.getLogger(__name__)

ARRAY_KEYS = tuple(VIEW_ARRAYS)  # the per-view arrays of a batch, as `augment` allocates them


def collate(arrays: dict[str, np.ndarray], meta: list[dict], global_index: int) -> dict[str, Any]:
    """The batch dict the trainer reads, from (B, N, ...) arrays (`augment.allocate_views`) and
    per-sample metadata:
    images (B,N,3,H,W) float32 in [0,1]; depth (B,N,H,W) float32 metres (0 = invalid);
    valid (B,N,H,W) bool; K (B,N,3,3), cam2world (B,N,4,4) float32 (OpenCV camera, world Y-up);
    local_points / world_points (B,N,H,W,3) float32 (zeros where invalid); metric (B,) bool;
    frame_indices (B,N) int64 (of the frames used: with data.skip_bad_frames a frame that did not
    decode is replaced by a neighbour, counted in bad_frames (B,) int64); plan_index (B,) int64
    (-1 when streamed); batch_index () int64
    (the step: shared by all ranks); source, sequence_id: lists of B str. Tensors share the
    arrays' memory (no copy)."""
    batch: dict[str, Any] = {k: torch.from_numpy(arrays[k]) for k in ARRAY_KEYS}
    batch["metric"] = torch.tensor([m["metric"] for m in meta], dtype=torch.bool)
    batch["frame_indices"] = torch.tensor([list(m["frame_indices"]) for m in meta], dtype=torch.int64)
    batch["plan_index"] = torch.tensor([m.get("plan_index", -1) for m in meta], dtype=torch.int64)
    batch["batch_index"] = torch.tensor(global_index, dtype=torch.int64)
    batch["bad_frames"] = torch.tensor([m.get("bad_frames", 0) for m in meta], dtype=torch.int64)
    batch["source"] = [m["source"] for m in meta]
    batch["sequence_id"] = [m["sequence_id"] for m in meta]
    return batch


def _worker_init(_: int) -> None:
    # One opencv thread per worker: workers are the parallelism, and oversubscribed cores cost
    # more than they give.
    cv2.setNumThreads(1)
    # A scheduler's SIGTERM / SIGUSR1 (SLURM signals every process of the job) is for the trainer,
    # which checkpoints at the next step and exits: a worker dying of it first would fail that
    # step instead. Workers still end with their parent (daemonic, and they watch it).
    import signal

    for sig in (signal.SIGTERM, signal.SIGUSR1):
        signal.signal(sig, signal.SIG_IGN)


def _end_workers_at_exit() -> None:
    """Kill the loader workers still alive when the process exits. They ignore SIGTERM
    (`_worker_init`), and multiprocessing's own exit handler ends daemonic children with
    SIGTERM and then waits for them: after an error re-raised from a worker, whose traceback
    keeps the loader (and its workers) alive, that wait never ended. Registered after
    multiprocessing's handler, so it runs first (atexit is last in, first out)."""
    import multiprocessing
    import signal

    children = [c for c in multiprocessing.active_children() if c.daemon]
    if children:
        # torch's SIGCHLD handler would report each as "killed by signal" (a traceback at exit)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    for child in children:
        child.kill()


_exit_hook_registered = False


def _worker_kwargs(num_workers: int, prefetch_factor: int) -> dict[str, Any]:
    """DataLoader arguments for worker processes ({} without workers), called just before the
    workers fork.

    OpenCV's thread pool does not survive fork(): a worker forked from a process whose pool
    has run hangs in its first OpenCV call (seen with cv2 5.1). Dropping the parent to one
    OpenCV thread before the workers start avoids that; the main process of a trainer does no
    OpenCV work worth threads."""
    if num_workers <= 0:
        return {}
    if cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)
    global _exit_hook_registered
    if not _exit_hook_registered:
        import atexit
        import multiprocessing.util  # noqa: F401 (its exit handler is registered at its import: before ours, so it runs after)

        atexit.register(_end_workers_at_exit)
        _exit_hook_registered = True
    return {"worker_init_fn": _worker_init, "prefetch_factor": prefetch_factor}


def _check_views(cfg: DataConfig) -> int:
    check_data_config(cfg)
    views = {s.num_views for s in cfg.sources}
    if len(views) != 1:
        raise ValueError(f"all sources of one loader must use the same num_views (a batch is one tensor), got "
                         f"{ {s.name: s.num_views for s in cfg.sources} }")
    return views.pop()


# ---------------------------------------------------------------- random access
class PlanDataset(Dataset):
    """Map-style: item i is rank's batch i of the epoch, materialised (read, decode, augment)."""

    def __init__(self, cfg: DataConfig, records: list[list[SequenceRecord]], batches: list[BatchPlan]):
        self.cfg, self.records, self.batches = cfg, records, batches
        self.reader = ShardReader()
        self.budget = BadFrameBudget(cfg.max_bad_frame_fraction)  # per process (each worker its copy)

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, i: int) -> dict[str, Any]:
        plan = self.batches[i]
        arrays = allocate_views((len(plan.draws), len(plan.draws[0].frames)), plan.size)
        meta = []
        for b, d in enumerate(plan.draws):
            rec = self.records[d.source][d.sequence]
            if self.cfg.skip_bad_frames:
                frames, used, bad = self.reader.read_frames_skipping(rec.shard, rec.sequence_id, rec.num_frames,
                                                                     list(d.frames), self.budget)
            else:
                frames, used, bad = self.reader.read_frames(rec.shard, rec.sequence_id, d.frames), d.frames, 0
            rng = np.random.default_rng(d.aug_seed)  # per draw: the same pixels whichever worker runs it
            augment_views(frames, plan.size, self.cfg.buckets.zoom_px, self.cfg.jitter, rng,
                          out={k: v[b] for k, v in arrays.items()})
            meta.append({"source": rec.source, "sequence_id": rec.sequence_id, "metric": rec.metric,
                         "frame_indices": used, "plan_index": d.plan_index, "bad_frames": bad})
        return collate(arrays, meta, plan.global_index)


class TrainLoader:
    """One rank's epoch of batches, resumable at batch granularity.

    `batches_consumed` counts batches handed to the caller; `load_state_dict` sets it, and the
    next iteration starts at that batch (workers are started there: nothing before it is read)."""

    def __init__(self, dataset: PlanDataset, *, epoch: int, rank: int, world_size: int, batch_size: int,
                 seed: int, num_workers: int, pin_memory: bool = False, prefetch_factor: int = 2):
        self.dataset = dataset
        self.epoch, self.rank, self.world_size, self.batch_size, self.seed = epoch, rank, world_size, batch_size, seed
        self.num_workers, self.pin_memory, self.prefetch_factor = num_workers, pin_memory, prefetch_factor
        self.batches_consumed = 0

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        start = self.batches_consumed
        dl = DataLoader(self.dataset, batch_size=None, sampler=range(start, len(self.dataset)),
                        num_workers=self.num_workers, pin_memory=self.pin_memory,
                        **_worker_kwargs(self.num_workers, self.prefetch_factor))
        for batch in dl:
            self.batches_consumed += 1
            yield batch

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "batches_consumed": self.batches_consumed, "seed": self.seed,
                "rank": self.rank, "world_size": self.world_size, "batch_size": self.batch_size,
                "num_batches": len(self)}

    def load_state_dict(self, state: dict[str, int]) -> None:
        """Resume inside this loader's epoch. The plan depends on seed, epoch, world size and batch
        size, so those must match (the rank may not: a restart may renumber processes only if
        it keeps their count, and then each rank resumes its own slice at the same step)."""
        for k in ("epoch", "seed", "world_size", "batch_size"):
            if int(state[k]) != getattr(self, k):
                raise ValueError(f"loader state has {k}={state[k]} but this loader was built with {k}={getattr(self, k)}")
        n = int(state["batches_consumed"])
        if not 0 <= n <= len(self):
            raise ValueError(f"loader state: batches_consumed={n} outside this epoch's 0..{len(self)}")
        self.batches_consumed = n


def index_sources(cfg: DataConfig) -> list[list[SequenceRecord]]:
    """Sequence records of every source (reads the manifests only)."""
    return [index_source(s) for s in cfg.sources]


def build_train_loader(cfg: DataConfig, *, rank: int = 0, world_size: int = 1, epoch: int = 0, batch_size: int = 1,
                       num_workers: int = 0, seed: int = 0,
                       records: list[list[SequenceRecord]] | None = None) -> TrainLoader:
    """The random-access training loader of one rank for one epoch (see the module docstring).
    `records` (from `index_sources`) may be passed to skip re-reading the manifests."""
    _check_views(cfg)
    for s in cfg.sources:
        if s.urls:
            raise ValueError(f"source '{s.name}' has urls: random access reads dataset folders (paths) only; "
                             "use build_stream_loader for streamed sources")
    records = records if records is not None else index_sources(cfg)
    # Member offsets of every shard, read here once per process (cached across epochs) so
    # forked workers inherit them rather than each re-reading headers every epoch.
    index_shards(r.shard for recs in records for r in recs)
    plan = epoch_plan(cfg, records, seed, epoch)
    batches = rank_batches(plan, cfg.buckets, batch_size, rank, world_size, seed, epoch)
    if not batches:
        raise ValueError(f"epoch of {len(plan)} samples holds no full global batch of {batch_size} x {world_size}")
    return TrainLoader(PlanDataset(cfg, records, batches), epoch=epoch, rank=rank, world_size=world_size,
                       batch_size=batch_size, seed=seed, num_workers=num_workers, pin_memory=cfg.pin_memory,
                       prefetch_factor=cfg.prefetch_factor)


# ---------------------------------------------------------------- streaming
def source_urls(src: SourceConfig) -> list[str]:
    """Shard URLs of a source: its `urls` (brace patterns expanded) then its folders' shards."""
    urls: list[str] = []
    for u in src.urls:
        urls.extend(wds.shardlists.expand_urls(u))
    for folder in src.paths:
        urls.extend(str(p) for p in shard_paths(folder))
    if not urls:
        raise ValueError(f"source '{src.name}': no urls and no paths")
    return urls


class _StreamDataset(IterableDataset):
    """Each worker streams its share of every source's shards, mixes the sources by weight and
    emits whole batches at one resolution each."""

    def __init__(self, cfg: DataConfig, *, rank: int, world_size: int, epoch: int, batch_size: int, seed: int,
                 batches_per_rank: int):
        self.cfg, self.rank, self.world_size, self.epoch = cfg, rank, world_size, epoch
        self.batch_size, self.seed, self.batches_per_rank = batch_size, seed, batches_per_rank
        self.urls = [source_urls(s) for s in cfg.sources]
        # Lazily: a source whose config sets `metric` reads no manifest.
        self.metric = [resolve_metric(s.metric, (read_manifest(f) for f in s.paths)) for s in cfg.sources]
        # Fixed-count and weighted sources mix as in the random-access plan.
        expected = expected_source_counts(cfg)
        self.probs = expected / expected.sum()

    def _source_stream(self, si: int, worker: int, num_workers: int) -> Iterator[dict]:
        src = self.cfg.sources[si]
        # The (rank, worker) -> shards assignment is fixed for the epoch, so no two workers
        # ever read the same shard in it; a worker that runs out re-reads its own shards
        # (in a new order, with new view draws) until the epoch's batch count is reached.
        order = np.random.default_rng([self.seed, self.epoch, si]).permutation(len(self.urls[si]))
        mine = [self.urls[si][j] for j in order][self.rank * num_workers + worker::self.world_size * num_workers]
        if not mine:
            return
        cycle = 0
        while True:
            rng_seed = [self.seed, self.epoch, si, self.rank, worker, cycle]
            shards = [mine[j] for j in np.random.default_rng(rng_seed).permutation(len(mine))]
            pipeline = wds.DataPipeline(
                wds.SimpleShardList(shards),
                wds.tarfile_to_samples(),
                group_sequences(),
                sample_view_sets(src.num_views, src.max_interval, src.unordered_prob, src.stream_buffer_sequences,
                                 src.stream_draws_per_sequence, lambda: np.random.default_rng(rng_seed)),
                decode_view_sets(BadFrameBudget(self.cfg.max_bad_frame_fraction) if self.cfg.skip_bad_frames else None),
            )
            got = False
            for vs in pipeline:
                got = True
                yield vs
            if not got:
                return
            cycle += 1

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info else (0, 1)
        streams = {si: self._source_stream(si, worker, num_workers) for si in range(len(self.cfg.sources))}
        rng = np.random.default_rng([self.seed, self.epoch, 0x57E, self.rank, worker])
        # Worker w makes batches w, w + W, ...: the DataLoader's round-robin returns them in order.
        mine = len(range(worker, self.batches_per_rank, num_workers))
        num_views = self.cfg.sources[0].num_views
        for b in range(mine):
            meta = []
            size = choose_resolution(self.cfg.buckets.resolutions, self.cfg.buckets.weights, rng)
            arrays = allocate_views((self.batch_size, num_views), size)
            while len(meta) < self.batch_size:
                if not streams:
                    raise RuntimeError(f"rank {self.rank} worker {worker}: every source stream is empty "
                                       "(fewer shards than ranks x workers?)")
                keys = sorted(streams)
                p = self.probs[keys] / self.probs[keys].sum()
                si = keys[int(rng.choice(len(keys), p=p))]
                vs = next(streams[si], None)
                if vs is None:
                    del streams[si]
                    continue
                augment_views(vs["frames"], size, self.cfg.buckets.zoom_px, self.cfg.jitter, rng,
                              out={k: v[len(meta)] for k, v in arrays.items()})
                meta.append({"source": self.cfg.sources[si].name, "sequence_id": vs["sequence_id"],
                             "metric": self.metric[si], "frame_indices": vs["frame_indices"]})
            yield collate(arrays, meta, worker + b * num_workers)


def build_stream_loader(cfg: DataConfig, *, rank: int = 0, world_size: int = 1, epoch: int = 0, batch_size: int = 1,
                        num_workers: int = 0, seed: int = 0) -> DataLoader:
    """A streaming loader over `urls` (and/or folders). The epoch length is
    (the sources' samples_per_epoch + data.samples_per_epoch for weighted ones) // (batch_size x world_size)
    batches per rank; shards are split by (rank, worker) after a per-epoch shuffle."""
    _check_views(cfg)
    total = int(round(expected_source_counts(cfg).sum()))
    n = num_batches(total, batch_size, world_size)
    if n < 1:
        raise ValueError(f"epoch of {total} samples holds no full global batch of {batch_size} x {world_size}")
    ds = _StreamDataset(cfg, rank=rank, world_size=world_size, epoch=epoch, batch_size=batch_size, seed=seed,
                        batches_per_rank=n)
    return DataLoader(ds, batch_size=None, num_workers=num_workers, pin_memory=cfg.pin_memory,
                      **_worker_kwargs(num_workers, cfg.prefetch_factor))
