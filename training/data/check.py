"""Up-front check that a trainer can run on its data sources, in seconds rather than hours in.

    report = check_sources(cfg.data)   # raises DataSourceError naming every problem found
    log.info(report.summary())

Reads each source's manifests and the member index of every tar it lists (the headers only,
the index the random-access loader builds anyway and then reuses), and decodes one frame per
dataset folder (a codec the machine lacks, e.g. EXR, fails there rather than at step 10 000).
It checks: the manifest reads and its version is known; every listed shard exists and is a
readable tar; every selected sequence is in its shard with frames 0..num_frames-1, each with
an rgb, a depth and a json member of non-zero size; every frame's `K` and `cam2world` (its json
member, read without the images) are finite (with `skip_bad_frames` such frames are counted and
left to the reader, which skips them); each source keeps at least one sequence of `num_views`
frames. Streamed sources (`urls`): local files are indexed the same way; remote URLs
(`pipe:`, `http://`, ...) cannot be checked without reading them and are reported as such.
It does not decode every image: a corrupt frame inside a readable member is found when it is
sampled (see `DataConfig.skip_bad_frames`). Imports no model code.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from datagen.shards import ShardFormatError, check_camera, sample_key

from .config import DataConfig, check_data_config
from .reader import ShardReader, index_source, index_tar, shard_index

log = logging.getLogger(__name__)

MAX_PROBLEMS_PER_SOURCE = 10
RGB_EXTS = ("rgb.jpg", "rgb.png")
DEPTH_EXTS = ("depth.png", "depth.npy", "depth.exr")


class DataSourceError(ValueError):
    """The trainer cannot run on these sources; the message lists the problems, each naming its
    file (and sample)."""


@dataclass
class SourceCheck:
    """What was found for one source."""

    name: str
    sequences: int = 0  # usable: selected and at least num_views frames long
    frames: int = 0
    shards: int = 0
    unchecked_urls: int = 0  # remote shard URLs, not readable without streaming them
    problems: list[str] = field(default_factory=list)


@dataclass
class SourcesReport:
    sources: list[SourceCheck]

    def summary(self) -> str:
        parts = []
        for s in self.sources:
            text = f"{s.name}: {s.sequences} sequences, {s.frames} frames in {s.shards} shards"
            if s.unchecked_urls:
                text += f" (+{s.unchecked_urls} remote shard URLs not checked)"
            parts.append(text)
        return "data sources checked: " + "; ".join(parts)


def _frame_problem(members, frame: int) -> str | None:
    """Why frame `frame` of an indexed sequence cannot be decoded, or None."""
    sizes = dict(zip(members.exts, members.offsets[frame, :, 1].tolist()))
    for what, exts in (("rgb", RGB_EXTS), ("depth", DEPTH_EXTS), ("json", ("json",))):
        present = [e for e in exts if sizes.get(e, -1) >= 0]
        if not present:
            return f"no {what} member ({' or '.join(exts)})"
        if all(sizes[e] == 0 for e in present):
            return f"empty {present[0]} member"
    return None


def _camera_problems(shard: str, sequence_id: str, members) -> list[tuple[int, str]]:
    """(frame, problem) for every frame whose json member the reader would refuse for its camera
    (`datagen.shards.check_camera`: non-finite or malformed K / cam2world), read without the
    images: such a frame's NaN would make its sample's scale NaN and zero the batch's targets."""
    import json

    j = members.exts.index("json")
    found = []
    with open(shard, "rb") as fh:
        for i, (offset, size) in enumerate(members.offsets[:, j].tolist()):
            fh.seek(offset)
            try:
                check_camera(json.loads(fh.read(size)))
            except ShardFormatError as exc:
                found.append((i, str(exc)))
            except (ValueError, KeyError, TypeError) as exc:
                found.append((i, f"json member without a numeric K and cam2world ({exc})"))
    return found


def _check_folders(src, check: SourceCheck, skip_bad_frames: bool = False) -> None:
    try:
        records = index_source(src)
    except (ShardFormatError, ValueError, OSError) as exc:
        check.problems.append(str(exc))
        return
    shards = sorted({r.shard for r in records})
    check.shards = len(shards)
    decoded_in: set[str] = set()
    reader = ShardReader()
    for rec in records:
        if len(check.problems) >= MAX_PROBLEMS_PER_SOURCE:
            return
        try:
            members = shard_index(rec.shard).get(rec.sequence_id)
        except ShardFormatError as exc:
            check.problems.append(str(exc))
            continue
        if members is None:
            check.problems.append(f"{rec.shard}: sequence '{rec.sequence_id}' of the manifest is not in this shard")
            continue
        if len(members.offsets) != rec.num_frames:
            check.problems.append(f"{rec.shard}: sequence '{rec.sequence_id}' has frames 0..{len(members.offsets) - 1} "
                                  f"in the shard, the manifest says {rec.num_frames}")
            continue
        bad = [(i, p) for i in range(rec.num_frames) if (p := _frame_problem(members, i))]
        if bad:
            i, p = bad[0]
            more = f" (and {len(bad) - 1} more frames)" if len(bad) > 1 else ""
            check.problems.append(f"{rec.shard}: sample '{sample_key(rec.sequence_id, i)}': {p}{more}")
            continue
        cams = _camera_problems(rec.shard, rec.sequence_id, members)
        if cams and skip_bad_frames:
            log.warning("source '%s': %s: %d frame(s) of '%s' have a bad camera (first: frame %d, %s); they will "
                        "be skipped as bad frames", src.name, rec.shard, len(cams), rec.sequence_id, *cams[0])
        elif cams:
            i, p = cams[0]
            more = f" (and {len(cams) - 1} more frames)" if len(cams) > 1 else ""
            check.problems.append(f"{rec.shard}: sample '{sample_key(rec.sequence_id, i)}': {p}{more}; exclude the "
                                  "sequence (exclude_sequences) or set data.skip_bad_frames=true")
            continue
        folder = str(Path(rec.shard).parent.parent)
        if folder not in decoded_in:  # one real decode per dataset folder: the codecs work here
            decoded_in.add(folder)
            try:
                reader.read_frames(rec.shard, rec.sequence_id, [0])
            except ShardFormatError as exc:
                check.problems.append(str(exc))
                continue
        check.sequences += 1
        check.frames += rec.num_frames


def _is_local(url: str) -> bool:
    return "://" not in url and not url.startswith("pipe:")


def _check_urls(src, check: SourceCheck) -> None:
    import webdataset as wds

    for pattern in src.urls:
        for url in wds.shardlists.expand_urls(pattern):
            if not _is_local(url):
                check.unchecked_urls += 1
                continue
            if not Path(url).is_file():
                check.problems.append(f"{url}: shard file not found")
                continue
            try:
                index = index_tar(url)
            except ShardFormatError as exc:
                check.problems.append(str(exc))
                continue
            check.shards += 1
            for seq, members in index.items():
                if len(members.offsets) >= src.num_views:
                    check.sequences += 1
                    check.frames += len(members.offsets)


def check_sources(cfg: DataConfig) -> SourcesReport:
    """Check that every source of `cfg` can be trained on (see the module docstring); returns
    what was found, or raises DataSourceError listing every problem (at most
    MAX_PROBLEMS_PER_SOURCE per source), each naming its file and sample."""
    check_data_config(cfg)
    checks = []
    for src in cfg.sources:
        check = SourceCheck(src.name)
        if src.paths:
            _check_folders(src, check, cfg.skip_bad_frames)
        if src.urls:
            _check_urls(src, check)
            if not check.problems and check.sequences == 0 and not check.unchecked_urls:
                check.problems.append(f"no sequence with at least {src.num_views} frames in {list(src.urls)}")
        checks.append(check)
    problems = [f"source '{c.name}': {p}" for c in checks for p in c.problems]
    if problems:
        raise DataSourceError(f"{len(problems)} problem(s) with the training data:\n  " + "\n  ".join(problems))
    report = SourcesReport(checks)
    log.info("%s", report.summary())
    return report
