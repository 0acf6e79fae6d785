"""Reading shard sets back into sequences of frames.

Two ways in, one decoder (`datagen.shards.decode_sample`):
- random access (local dataset folders): `index_source` reads the manifests into
  `SequenceRecord`s; `index_shards` reads each tar's headers once into a compact per-process
  member index (built in the main process, inherited by forked workers); `ShardReader` then
  reads just the frames a sample needs with a seek per member. This is what
  gives exact epochs and exact resume.
- streaming (any URL webdataset opens: local paths, `pipe:` commands for object storage, http):
  webdataset-style stages that run after `wds.tarfile_to_samples()`: `group_sequences` turns
  consecutive frames into whole sequences (a sequence never spans shards and is stored in
  order), `sample_view_sets` keeps a bounded buffer of sequences and draws view subsets from
  it, `decode_view_sets` decodes only the chosen frames.
Imports no model code.
"""
from __future__ import annotations

import fnmatch
import logging
import os
import tarfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import webdataset as wds

from datagen.shards import SHARD_DIR, DecodedFrame, ShardFormatError, decode_sample, read_manifest, sample_key, split_key, split_member
from slamformer.core.logs import progress

from .config import SourceConfig
from .views import sample_views

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- manifests
@dataclass(frozen=True)
class SequenceRecord:
    """One sequence of a source, as the manifest lists it."""

    source: str
    sequence_id: str
    shard: str  # local path of the tar holding the whole sequence
    num_frames: int
    metric: bool


def manifest_metric(manifest: dict) -> bool | None:
    """The metric flag a manifest (as `read_manifest` returns it) carries, or None. The reader
    (datagen.manifest) fills the top-level `metric` from `source.metric` where only that is set."""
    src = manifest.get("source")
    if isinstance(src, dict) and src.get("metric") is not None:
        return bool(src["metric"])
    return None if manifest.get("metric") is None else bool(manifest["metric"])


def resolve_metric(override: bool | None, manifests: Iterable[dict]) -> bool:
    """A source's metric flag: the config's `metric` when set, else the first flag the
    manifests carry, else True (our generated data is metric unless marked)."""
    if override is not None:
        return bool(override)
    for manifest in manifests:
        flag = manifest_metric(manifest)
        if flag is not None:
            return flag
    return True


def sequence_selected(sequence_id: str, include: list[str], exclude: list[str]) -> bool:
    """A source's sequence filter: fnmatch patterns, `include` empty = every sequence."""
    if include and not any(fnmatch.fnmatchcase(sequence_id, p) for p in include):
        return False
    return not any(fnmatch.fnmatchcase(sequence_id, p) for p in exclude)


def index_source(cfg: SourceConfig) -> list[SequenceRecord]:
    """All usable sequences of a source's dataset folders, in manifest order.

    Sequences shorter than `num_views` cannot give a sample and are left out (logged). A missing
    shard or a source left without sequences is an error naming the folder."""
    if not cfg.paths:
        raise ValueError(f"source '{cfg.name}': random access needs `paths` (dataset folders); use the streaming loader for `urls`")
    records: list[SequenceRecord] = []
    short = 0
    for folder in cfg.paths:
        folder = Path(folder)
        manifest = read_manifest(folder)
        metric = resolve_metric(cfg.metric, [manifest])
        for seq in manifest["sequences"]:
            if not sequence_selected(str(seq["id"]), cfg.sequences, cfg.exclude_sequences):
                continue
            shard = folder / SHARD_DIR / seq["shard"]
            if not shard.is_file():
                raise ShardFormatError(f"{folder / 'manifest.json'}: sequence '{seq['id']}' lists shard {shard}, which does not exist")
            n = int(seq["num_frames"])
            if n < cfg.num_views:
                short += 1
                continue
            records.append(SequenceRecord(cfg.name, str(seq["id"]), str(shard), n, metric))
    if short:
        log.warning("source '%s': %d sequence(s) shorter than num_views=%d left out", cfg.name, short, cfg.num_views)
    if not records:
        selection = (f" matching {list(cfg.sequences)}" if cfg.sequences else "") + \
            (f" not matching {list(cfg.exclude_sequences)}" if cfg.exclude_sequences else "")
        raise ValueError(f"source '{cfg.name}': no sequence{selection} with at least {cfg.num_views} frames "
                         f"in {list(cfg.paths)}")
    return records


# ---------------------------------------------------------------- random access
@dataclass(frozen=True)
class SequenceMembers:
    """Where one sequence's frames lie in its tar: `offsets[frame, j]` = (data offset, size) of
    member `exts[j]`; size -1 where a frame lacks that member (or the frame is missing).
    Compact on purpose (~50 bytes a frame): every worker holds the index of every shard."""

    exts: tuple[str, ...]
    offsets: np.ndarray  # (num_frames, len(exts), 2) int64


def index_tar(path: str | Path) -> dict[str, SequenceMembers]:
    """{sequence id: SequenceMembers} of a local tar shard, from one pass over its headers."""
    frames: dict[str, dict[int, dict[str, tuple[int, int]]]] = {}
    try:
        with tarfile.open(path, "r:") as tar:
            for m in tar:
                if not m.isfile():
                    continue
                key, ext = split_member(m.name)
                seq, idx = split_key(key)
                frames.setdefault(seq, {}).setdefault(idx, {})[ext] = (m.offset_data, m.size)
    except (tarfile.TarError, OSError) as exc:
        raise ShardFormatError(f"{path}: not a readable tar shard: {exc}") from None
    except ShardFormatError as exc:
        raise ShardFormatError(f"{path}: {exc}") from None
    out = {}
    for seq, by_frame in frames.items():
        exts = tuple(sorted({e for members in by_frame.values() for e in members}))
        offsets = np.full((max(by_frame) + 1, len(exts), 2), -1, dtype=np.int64)
        for i, members in by_frame.items():
            for j, e in enumerate(exts):
                if e in members:
                    offsets[i, j] = members[e]
        out[seq] = SequenceMembers(exts, offsets)
    return out


# Per process; filled in the main process before workers fork (`index_shards`), so workers
# inherit it instead of each re-reading every shard's headers every epoch.
_TAR_INDEX: dict[str, tuple[tuple[int, int], dict[str, SequenceMembers]]] = {}


def shard_index(shard: str | Path) -> dict[str, SequenceMembers]:
    """The (cached) member index of a shard; re-read when the file's size or mtime changed."""
    shard = str(shard)
    try:
        st = os.stat(shard)
    except OSError as exc:
        raise ShardFormatError(f"{shard}: cannot read shard: {exc}") from None
    stamp = (st.st_size, st.st_mtime_ns)
    hit = _TAR_INDEX.get(shard)
    if hit is None or hit[0] != stamp:
        hit = (stamp, index_tar(shard))
        _TAR_INDEX[shard] = hit
    return hit[1]


def index_shards(shards: Iterable[str | Path]) -> None:
    """Index every shard now (with a progress bar), e.g. in the main process before forking."""
    shards = sorted({str(s) for s in shards})
    for s in progress(shards, desc="index shards", total=len(shards)):
        shard_index(s)


class ShardReader:
    """Reads chosen frames of a sequence from local shards by seeking to their members."""

    def read_raw(self, shard: str, sequence_id: str, frame_indices: Iterable[int]) -> list[dict[str, Any]]:
        """Raw webdataset-style samples ({"__key__", "__url__", ext: bytes}) of the given frames."""
        members = shard_index(shard).get(sequence_id)
        out = []
        with open(shard, "rb") as fh:
            for i in frame_indices:
                key = sample_key(sequence_id, int(i))
                if members is None or not 0 <= i < len(members.offsets) or (members.offsets[i, :, 1] < 0).all():
                    raise ShardFormatError(f"{shard}: no sample '{key}' (manifest and shard disagree)")
                sample: dict[str, Any] = {"__key__": key, "__url__": shard}
                for ext, (offset, size) in zip(members.exts, members.offsets[i].tolist()):
                    if size >= 0:
                        fh.seek(offset)
                        sample[ext] = fh.read(size)
                out.append(sample)
        return out

    def read_frames(self, shard: str, sequence_id: str, frame_indices: Iterable[int]) -> list[DecodedFrame]:
        return [decode_sample(s) for s in self.read_raw(shard, sequence_id, frame_indices)]

    def read_frames_skipping(self, shard: str, sequence_id: str, num_frames: int, frame_indices: list[int],
                             budget: "BadFrameBudget") -> tuple[list[DecodedFrame], list[int], int]:
        """Like read_frames, but a frame that does not decode is replaced by the nearest frame of
        the sequence (not already chosen) that does, counted in `budget`. Returns (frames, the
        frame indices actually used, ascending where the request was, number replaced)."""
        chosen = [int(i) for i in frame_indices]
        used = set(chosen)
        got: list[tuple[int, DecodedFrame]] = []
        replaced = 0
        for i, raw in zip(chosen, self.read_raw(shard, sequence_id, chosen)):
            try:
                got.append((i, decode_sample(raw)))
                budget.count_good()
                continue
            except ShardFormatError as exc:
                budget.count_bad(raw["__key__"], exc)
            replaced += 1
            for j in sorted(range(num_frames), key=lambda j: (abs(j - i), j)):
                if j in used:
                    continue
                used.add(j)
                try:
                    got.append((j, self.read_frames(shard, sequence_id, [j])[0]))
                    budget.count_good()
                    break
                except ShardFormatError as exc:
                    budget.count_bad(sample_key(sequence_id, j), exc)
            else:
                raise ShardFormatError(f"{shard}: sequence '{sequence_id}': no frame left that decodes")
        if chosen == sorted(chosen):  # an ordered draw stays ordered
            got.sort(key=lambda x: x[0])
        return [f for _, f in got], [i for i, _ in got], replaced


class BadFrameLimit(RuntimeError):
    """More frames failed to decode than `data.max_bad_frame_fraction` allows."""


class BadFrameBudget:
    """Frames read and frames that failed to decode, in this process (each DataLoader worker
    has its own). A bad frame is logged with its key; once bad frames exceed `max_fraction` of
    max(frames read, MIN_FRAMES) the run stops (BadFrameLimit), so a few corrupt frames early
    on do not end it but a broken dataset does."""

    MIN_FRAMES = 1000

    def __init__(self, max_fraction: float):
        self.max_fraction = float(max_fraction)
        self.read = 0
        self.bad = 0

    def count_good(self, n: int = 1) -> None:
        self.read += n

    def count_bad(self, key: str, exc: Exception) -> None:
        self.read += 1
        self.bad += 1
        log.warning("bad frame %s skipped (%d of %d frames read in this process): %s", key, self.bad, self.read, exc)
        if self.bad > self.max_fraction * max(self.read, self.MIN_FRAMES):
            raise BadFrameLimit(f"{self.bad} of {self.read} frames read failed to decode, more than "
                                f"data.max_bad_frame_fraction={self.max_fraction} allows; last: {exc}")


# ---------------------------------------------------------------- streaming stages
def _group_sequences(samples: Iterable[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    current: dict[str, Any] | None = None
    for s in samples:
        seq, idx = split_key(s["__key__"])
        url = s.get("__url__")
        if current is None or seq != current["sequence_id"] or url != current["__url__"]:
            if current is not None:
                yield current
            current = {"sequence_id": seq, "__url__": url, "frames": []}
        if idx != len(current["frames"]):
            raise ShardFormatError(f"{url}: sequence '{seq}' frame {idx} arrives at position {len(current['frames'])}; "
                                   "frames must be stored in order, starting at 0")
        current["frames"].append(s)
    if current is not None:
        yield current


group_sequences = wds.pipelinefilter(_group_sequences)
group_sequences.__doc__ = """Stage: raw frame samples -> {"sequence_id", "__url__", "frames": [raw samples in order]}."""


def _sample_view_sets(sequences: Iterable[dict[str, Any]], num_views: int, max_interval: int, unordered_prob: float,
                      buffer_sequences: int, draws_per_sequence: int,
                      rng_factory: Callable[[], np.random.Generator]) -> Iterator[dict[str, Any]]:
    rng = rng_factory()  # made when iteration starts, i.e. inside the DataLoader worker
    buffer: list[list] = []

    def draw() -> dict[str, Any]:
        j = int(rng.integers(len(buffer)))
        seq, left = buffer[j]
        frames = sample_views(len(seq["frames"]), num_views, max_interval, unordered_prob, rng)
        if left <= 1:
            buffer[j] = buffer[-1]
            buffer.pop()
        else:
            buffer[j][1] = left - 1
        return {"sequence_id": seq["sequence_id"], "__url__": seq["__url__"], "frame_indices": frames,
                "frames": [seq["frames"][i] for i in frames]}

    for seq in sequences:
        if len(seq["frames"]) < num_views:
            continue
        buffer.append([seq, draws_per_sequence])
        while len(buffer) >= buffer_sequences:
            yield draw()
    while buffer:
        yield draw()


sample_view_sets = wds.pipelinefilter(_sample_view_sets)
sample_view_sets.__doc__ = """Stage: whole sequences -> view sets, drawn from a buffer of `buffer_sequences` sequences
(each used `draws_per_sequence` times); frames chosen by `views.sample_views`."""


def _decode_view_sets(view_sets: Iterable[dict[str, Any]], budget: BadFrameBudget | None = None) -> Iterator[dict[str, Any]]:
    for vs in view_sets:
        if budget is None:
            yield {**vs, "frames": [decode_sample(s) for s in vs["frames"]], "bad_frames": 0}
            continue
        # a stream cannot go back for a replacement frame: a view set with a bad frame is dropped
        frames: list[DecodedFrame] | None = []
        for raw in vs["frames"]:
            try:
                frames.append(decode_sample(raw))
            except ShardFormatError as exc:
                budget.count_bad(raw.get("__key__", "?"), exc)
                frames = None
                break
        if frames is not None:
            budget.count_good(len(frames))
            yield {**vs, "frames": frames, "bad_frames": 0}


decode_view_sets = wds.pipelinefilter(_decode_view_sets)
decode_view_sets.__doc__ = """Stage: decode (opencv) only the frames a view set kept. With a BadFrameBudget, a view set
holding a frame that does not decode is dropped and counted instead of stopping the stream."""
