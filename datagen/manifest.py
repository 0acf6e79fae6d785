"""The dataset manifest (`manifest.json`): its schema, its one writer and its one reader.
Torch-free; imports nothing of slamformer beyond `slamformer.core`.

Every producer of a dataset folder (`datagen generate` / `merge`, `training.data.convert`) builds
a `Manifest` and writes it with `write`; every consumer (validate, inspect, the training reader)
reads it with `read` (or `datagen.shards.read_manifest`, the same reader returning the
JSON-shaped dict). The reader checks `format_version` and upgrades older versions, so one
in-memory form serves every dataset the project can make.

Format version 2 (written now):
  format_version  2
  generator       {"name": "datagen" | "training.data.convert", "version": str, ...}
                  (the converter adds "dataset": the layout name)
  config          the resolved config / options (a dict); the generator's `out` and
                  `scenes.cache_dir` are where the last run that wrote something had them (a
                  dataset read, rerun or merged where it lies now is not rewritten to say so)
  config_hash     hash of what determines the content (never the output folder or the number
                  of workers: two folders made with the same settings agree)
  seed, split     int | None, str | None
  source          {...}: where the data came from; `metric` in it (bool) when known
  metric          bool | None (the same as source.metric, for older readers)
  sequences       [SequenceEntry]: `id`, `shard`, `num_frames`, `scene_id` and whatever else the
                  producer records (generator: path_length_m, start_goal_geodesic_m, floors,
                  regions, category, width, height, K, ...; converter: bad_frames, overlap, ...)
  skipped         [SkippedEntry]: one per skipped sequence: `scene_id`, `sequence_id`, `reason`,
                  `retried` (true when a rerun tries it again: unreadable files, as opposed to a
                  property of the scene such as no long-enough path)
  errors          [ErrorEntry]: `sequence_id`, `reason` (failed; a rerun retries them)
  planned_sequences, complete   int | None, bool | None
  totals          {"sequences", "frames", "shards"} (computed by the writer)
  written_at      UTC time of writing
  shard_digests   {shard: {"bytes": int, "sha256": str}}: each shard as its writer left it, from
                  the done-records (absent in manifests written before it was recorded);
                  `datagen validate` and `merge` compare the files with it
and any further top-level fields (e.g. the converter's `bad_frame_counts`), kept as they are.

Paths inside a dataset folder (shards, trajectories, cached scenes) are stored relative to it,
so a moved or copied dataset reads, validates and resumes where it lies.

`write` leaves a manifest.json that already holds the content as it is, so a finished dataset
can be merged again on read-only storage; a write that storage or permissions refuse is
DatasetNotWritable (one line naming the folder and what had to be written).

Format version 1 (read, upgraded): the generator wrote `skipped` as {scene_id, sequences: [ids],
reason} and `errors` as {sequence, reason}; the converter wrote `generator` as a string
"training.data.convert (<dataset>) v<version>".
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import tempfile
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Optional

import numpy as np

from slamformer.core.io import atomic_write_json

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
MANIFEST = "manifest.json"


class ManifestError(ValueError):
    """A manifest that does not follow the schema; the message names the file."""


class DatasetDamaged(RuntimeError):
    """A dataset whose files no longer hold what its records or manifest say was written (a
    finished shard missing, truncated or corrupt, a listed sequence without a record): `merge`
    refuses to write a manifest without it. One line naming what is missing; exit 1."""


class DatasetNotWritable(OSError):
    """A dataset folder that has to be written (sequences left to generate, a manifest that
    changed) where writing is refused: read-only storage, no permission. One line naming the
    folder, the reason and what had to be written; exit 2 (an environment problem). A finished,
    unchanged dataset is never written, so it never raises this. An OSError made from the line
    alone (no errno, no filename), so a caller that prints an OSError prints the line."""


_REFUSED = (errno.EROFS, errno.EACCES, errno.EPERM)  # read-only storage, no permission
_RERUN_ELSEWHERE = "run it where the folder can be written (a finished, unchanged dataset needs no writes)"


@contextlib.contextmanager
def writing(folder: str | os.PathLike, what: str, remedy: str = _RERUN_ELSEWHERE):
    """Turn a write that storage or permissions refuse inside the block into DatasetNotWritable
    naming `folder`, `what` (what has to be written there, and why) and `remedy`; other
    OSErrors pass."""
    try:
        yield
    except OSError as exc:
        if exc.errno not in _REFUSED:
            raise
        reason = "read-only storage" if exc.errno == errno.EROFS else f"not writable ({exc.strerror})"
        raise DatasetNotWritable(f"{folder}: {reason}, and {what}; {remedy}") from None


def check_writable(folder: str | os.PathLike, what: str, remedy: str = _RERUN_ELSEWHERE) -> None:
    """DatasetNotWritable (see `writing`) unless a file can be created in `folder` (an unnamed
    temporary one, gone when closed): before work whose first write would come late."""
    with writing(folder, what, remedy), tempfile.TemporaryFile(dir=folder):
        pass


def to_jsonable(value: Any) -> Any:
    """numpy arrays and scalars (nested in dicts / lists) -> plain JSON values."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, dict):
        return {k: to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    return value


def _known(cls) -> list[str]:
    return [f.name for f in fields(cls) if f.name != "extra"]


def _split(cls, d: dict) -> tuple[dict, dict]:
    names = set(_known(cls))
    return {k: v for k, v in d.items() if k in names}, {k: v for k, v in d.items() if k not in names}


@dataclass
class SequenceEntry:
    """One sequence of the dataset: all its frames are in `shard`, stored in order."""

    id: str
    shard: str
    num_frames: int
    scene_id: Optional[str] = None
    extra: dict = field(default_factory=dict)  # producer-specific fields, kept as written

    @classmethod
    def from_dict(cls, d: dict, where: str = "sequence") -> "SequenceEntry":
        if not isinstance(d, dict):
            raise ManifestError(f"{where} is not an object")
        missing = [k for k in ("id", "shard", "num_frames") if k not in d]
        if missing:
            raise ManifestError(f"{where} lacks {missing}")
        known, extra = _split(cls, d)
        try:
            known["num_frames"] = int(known["num_frames"])
        except (TypeError, ValueError):
            raise ManifestError(f"{where}: num_frames {d['num_frames']!r} is not an integer") from None
        if known["num_frames"] < 0:
            raise ManifestError(f"{where}: num_frames {known['num_frames']} is negative")
        known["id"], known["shard"] = str(known["id"]), str(known["shard"])
        return cls(**known, extra=extra)

    def to_dict(self) -> dict:
        d = {"id": self.id, "scene_id": self.scene_id, "shard": self.shard, "num_frames": self.num_frames}
        d.update(self.extra)
        return d


@dataclass
class SkippedEntry:
    """A sequence that is not in the dataset, and why."""

    scene_id: Optional[str]
    sequence_id: Optional[str]
    reason: str
    retried: bool = False  # a rerun tries it again (unreadable files), vs a property of the scene

    @classmethod
    def from_dict(cls, d: dict, where: str = "skipped") -> "SkippedEntry":
        if not isinstance(d, dict) or "reason" not in d:
            raise ManifestError(f"{where} is not an object with a 'reason'")
        return cls(d.get("scene_id"), d.get("sequence_id"), str(d["reason"]), bool(d.get("retried", False)))

    def to_dict(self) -> dict:
        return {"scene_id": self.scene_id, "sequence_id": self.sequence_id, "reason": self.reason,
                "retried": self.retried}


@dataclass
class ErrorEntry:
    """A sequence whose generation failed unexpectedly (a rerun retries it)."""

    sequence_id: str
    reason: str

    def to_dict(self) -> dict:
        return {"sequence_id": self.sequence_id, "reason": self.reason}


@dataclass
class Manifest:
    generator: dict
    config: dict
    config_hash: Optional[str]
    sequences: list[SequenceEntry] = field(default_factory=list)
    skipped: list[SkippedEntry] = field(default_factory=list)
    errors: list[ErrorEntry] = field(default_factory=list)
    seed: Optional[int] = None
    split: Optional[str] = None
    source: dict = field(default_factory=dict)
    metric: Optional[bool] = None
    planned_sequences: Optional[int] = None
    complete: Optional[bool] = None
    written_at: Optional[str] = None
    format_version: int = FORMAT_VERSION
    extra: dict = field(default_factory=dict)  # further top-level fields, kept as written

    @property
    def totals(self) -> dict:
        return {"sequences": len(self.sequences), "frames": int(sum(s.num_frames for s in self.sequences)),
                "shards": len({s.shard for s in self.sequences})}

    def shards(self) -> list[str]:
        """Shard file names in manifest order, each once."""
        return list(dict.fromkeys(s.shard for s in self.sequences))

    def to_dict(self) -> dict:
        d = {"format_version": self.format_version, "generator": self.generator, "config": self.config,
             "config_hash": self.config_hash, "seed": self.seed, "split": self.split, "source": self.source,
             "metric": self.metric, "sequences": [s.to_dict() for s in self.sequences],
             "skipped": [s.to_dict() for s in self.skipped], "errors": [e.to_dict() for e in self.errors],
             "planned_sequences": self.planned_sequences, "complete": self.complete, "totals": self.totals,
             "written_at": self.written_at}
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict, where: str = MANIFEST) -> "Manifest":
        """The current-version Manifest of a manifest dict of any readable version."""
        if not isinstance(d, dict):
            raise ManifestError(f"{where}: top level is not an object")
        version = d.get("format_version", FORMAT_VERSION)
        if isinstance(version, bool) or version not in READABLE_VERSIONS:  # True == 1 in Python
            raise ManifestError(f"{where}: format_version {version!r}, this reader knows {list(READABLE_VERSIONS)}")
        d = _upgrade_v1(d) if version == 1 else dict(d)
        seqs = d.pop("sequences", []) or []
        if not isinstance(seqs, list):
            raise ManifestError(f"{where}: 'sequences' is not a list")
        sequences = [SequenceEntry.from_dict(s, f"{where}: sequences[{i}]") for i, s in enumerate(seqs)]
        skipped = [SkippedEntry.from_dict(s, f"{where}: skipped[{i}]") for i, s in enumerate(d.pop("skipped", []) or [])]
        errors = []
        for i, e in enumerate(d.pop("errors", []) or []):
            if not isinstance(e, dict) or "sequence_id" not in e:
                raise ManifestError(f"{where}: errors[{i}] is not an object with a 'sequence_id'")
            errors.append(ErrorEntry(str(e["sequence_id"]), str(e.get("reason", ""))))
        d.pop("totals", None)  # always recomputed
        d["format_version"] = FORMAT_VERSION
        generator = d.get("generator")
        if generator is None:
            d["generator"] = {}
        elif not isinstance(generator, dict):
            raise ManifestError(f"{where}: 'generator' is not an object")
        d.setdefault("config", {})
        d.setdefault("config_hash", None)
        d["source"] = d.get("source") or {}
        if d.get("metric") is None and isinstance(d["source"], dict) and "metric" in d["source"]:
            d["metric"] = bool(d["source"]["metric"])
        known, extra = _split(cls, d)
        return cls(**{k: v for k, v in known.items() if k not in ("sequences", "skipped", "errors")},
                   sequences=sequences, skipped=skipped, errors=errors, extra=extra)


_V1_CONVERTER = re.compile(r"^(?P<name>\S+) \((?P<dataset>[^)]*)\) v(?P<version>\S+)$")


def _upgrade_v1(d: dict) -> dict:
    d = dict(d)
    gen = d.get("generator")
    if isinstance(gen, str):
        m = _V1_CONVERTER.match(gen)
        d["generator"] = m.groupdict() if m else {"name": gen}
    skipped = []
    for s in d.get("skipped", []) or []:
        if isinstance(s, dict) and isinstance(s.get("sequences"), list):
            skipped += [{"scene_id": s.get("scene_id"), "sequence_id": sid, "reason": s.get("reason", "")}
                        for sid in s["sequences"]]
        else:
            skipped.append(s)
    d["skipped"] = skipped
    d["errors"] = [{"sequence_id": e.get("sequence_id", e.get("sequence")), "reason": e.get("reason", "")}
                   if isinstance(e, dict) else e for e in d.get("errors", []) or []]
    return d


# ---------------------------------------------------------------- the writer and the reader
def _on_disk(path: Path) -> dict | None:
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return old if isinstance(old, dict) else None


def changes(dataset_dir: str | os.PathLike, manifest: Manifest) -> list[str] | None:
    """The top-level fields in which `manifest` differs from `<dataset_dir>/manifest.json`
    (`written_at` aside): [] when writing it would change nothing, None when there is no
    readable manifest there."""
    old = _on_disk(Path(dataset_dir) / MANIFEST)
    if old is None:
        return None
    manifest.format_version = FORMAT_VERSION
    new = to_jsonable(manifest.to_dict())
    return [k for k in dict.fromkeys([*new, *old]) if k != "written_at" and old.get(k) != new.get(k)]


def write(dataset_dir: str | os.PathLike, manifest: Manifest) -> bool:
    """Write `<dataset_dir>/manifest.json` atomically (totals and write time filled in); True
    when it was written, False when the file there already holds it.

    An unchanged manifest is not rewritten (a finished dataset on read-only storage can be
    merged / validated again), so `written_at` says when the content last changed. A changed
    one where the folder cannot be written: DatasetNotWritable (what changed, in one line)."""
    folder = Path(dataset_dir)
    path = folder / MANIFEST
    changed = changes(folder, manifest)
    if changed == []:
        manifest.written_at = _on_disk(path).get("written_at")
        return False
    manifest.written_at = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    content = to_jsonable(manifest.to_dict())
    what = f"{MANIFEST} has to be written ({'none there' if changed is None else 'changed: ' + ', '.join(changed)})"
    with writing(folder, what):
        atomic_write_json(path, content)
    return True


def read(dataset_dir: str | os.PathLike) -> Manifest:
    """Read and check `<dataset_dir>/manifest.json` (any readable version); errors name the file."""
    path = Path(dataset_dir) / MANIFEST
    if not path.is_file():
        raise ManifestError(f"{path}: no manifest (is this a dataset folder?)")
    try:
        raw = json.loads(path.read_text(encoding="utf-8-sig"))
    except UnicodeDecodeError as exc:
        raise ManifestError(f"{path}: not UTF-8 text: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ManifestError(f"{path}: not valid JSON: {exc}") from None
    except OSError as exc:
        raise ManifestError(f"{path}: cannot read: {exc}") from None
    if isinstance(raw, dict) and "format_version" not in raw:
        raise ManifestError(f"{path}: no format_version (not a dataset manifest?)")
    return Manifest.from_dict(raw, str(path))


# ---------------------------------------------------------------- converted datasets
# `training.data.convert` writes, next to the shards, `convert/header.json` (the manifest's
# fields other than sequences, plus `planned_shards`) and one done-record `convert/<shard>.json`
# per finished shard ({shard, options_hash, planned, sequences, skipped, bad_frame_counts}).
# The manifest is rebuilt from them here, so `datagen merge` rebuilds a converted dataset's
# manifest without importing the converters (datagen never imports training).
CONVERT_DIR = "convert"
CONVERT_HEADER = "header.json"
SHARD_DIR_NAME = "shards"  # datagen.shards.SHARD_DIR (not imported: datagen.shards imports this module)


def write_if_changed(path: Path, obj: Any) -> None:
    """Atomically write JSON unless the file already holds exactly `obj` (read-only reruns)."""
    obj = to_jsonable(obj)
    try:
        if json.loads(path.read_text(encoding="utf-8")) == obj:
            return
    except (OSError, ValueError):
        pass
    atomic_write_json(path, obj)


def is_converted(dataset_dir: str | os.PathLike) -> bool:
    return (Path(dataset_dir) / CONVERT_DIR / CONVERT_HEADER).is_file()


# ---------------------------------------------------------------- whose folder is this
GENERATED = "datagen"  # the `generator.name` each producer writes
CONVERTED = "training.data.convert"
RUN_FILE = "run.json"  # written first by `datagen generate`


def other_dataset(dataset_dir: str | os.PathLike, producer: str) -> str | None:
    """Why `producer` (GENERATED or CONVERTED) must not write into `dataset_dir`, None when it may
    (no dataset there yet, or one it made itself: a resume). Generate and convert both write
    `manifest.json` and `shards/<split>-NNNNNN.tar`, so writing into another's folder overwrites
    that dataset; so would writing over a manifest.json of unknown origin. The line names the
    folder and what it holds; the callers refuse with it (exit 2) before writing anything."""
    folder = Path(dataset_dir)
    if (folder / CONVERT_DIR / CONVERT_HEADER).is_file():
        found, evidence = CONVERTED, f"{CONVERT_DIR}/{CONVERT_HEADER}"
    elif (folder / RUN_FILE).is_file():
        found, evidence = GENERATED, RUN_FILE
    elif (folder / MANIFEST).is_file():
        try:
            found, evidence = read(folder).generator.get("name"), MANIFEST
        except ManifestError as exc:
            return f"{folder}: holds a {MANIFEST} that is not one this project can read ({exc}); not writing over it"
    else:
        return None
    if found == producer:
        return None
    what = {GENERATED: "a dataset made by 'datagen generate'", CONVERTED: "a dataset made by training.data.convert"}.get(
        found, f"a dataset of another producer (generator {found!r})")
    return f"{folder}: holds {what} ({evidence}); writing into it would overwrite its shards and manifest: choose a new folder"


def _rerun(manifest: Manifest) -> str:
    return {GENERATED: "rerun 'datagen generate' with its config",
            CONVERTED: "rerun training.data.convert"}.get(manifest.generator.get("name"), "rerun what made it")


def check_nothing_lost(dataset_dir: str | os.PathLike, new: Manifest) -> None:
    """DatasetDamaged when `new` would drop a sequence the manifest on disk lists (generated,
    converted or skipped): rebuilt from the same records, a manifest only ever gains, so a
    sequence that vanishes means its record went missing, and writing `new` would hide that."""
    folder = Path(dataset_dir)
    try:
        old = read(folder)
    except ManifestError:
        return  # none yet (or unreadable: nothing it promised can be told)
    kept = {s.id for s in new.sequences} | {s.sequence_id for s in new.skipped}
    lost = [s.id for s in old.sequences if s.id not in kept] + \
           [s.sequence_id for s in old.skipped if s.sequence_id is not None and s.sequence_id not in kept]
    if lost:
        raise DatasetDamaged(f"{folder / MANIFEST} lists {len(lost)} sequence(s) that no finished record supports any "
                             f"more ({', '.join(lost[:5])}{', ...' if len(lost) > 5 else ''}); the manifest is left "
                             f"as it was ({_rerun(new)} to redo them)")


def damaged_line(folder: Path, damaged: list[tuple[str, str, str]], manifest: Manifest | None = None) -> str:
    """One line for DatasetDamaged: [(shard, sequence ids, problem)], the first three named."""
    parts = [f"{SHARD_DIR_NAME}/{shard} ({ids}): {problem}" for shard, ids, problem in damaged[:3]]
    more = f"; and {len(damaged) - 3} more" if len(damaged) > 3 else ""
    rerun = _rerun(manifest) if manifest is not None else "rerun what made it"
    return (f"{folder}: {len(damaged)} finished shard(s) missing or damaged: {'; '.join(parts)}{more}; "
            f"the manifest is left as it was ({rerun} to redo them)")


def merge_converted(dataset_dir: str | os.PathLike, verify: bool = False) -> Manifest:
    """The manifest of a converted dataset from its header and the done-records of its planned
    shards (in plan order; a shard without a matching record is not finished).

    verify (`datagen merge`): every finished shard must have the size and sha256 its record
    holds, else DatasetDamaged naming it. Without it (the converter's own rebuild, after it
    checked or wrote every shard) a finished shard whose tar is missing counts as unfinished."""

    folder = Path(dataset_dir)
    header_path = folder / CONVERT_DIR / CONVERT_HEADER
    try:
        header = json.loads(header_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ManifestError(f"{header_path}: unreadable conversion header: {exc}") from None
    planned_shards = header.pop("planned_shards", [])
    planned_total = header.pop("planned_sequences", None)
    skipped = list(header.pop("skipped", []) or [])
    sequences, bad_total, finished, digests, damaged = [], {}, 0, {}, []
    for shard in planned_shards:
        rec_path = folder / CONVERT_DIR / (Path(shard).stem + ".json")
        try:
            rec = json.loads(rec_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if not isinstance(rec, dict) or rec.get("options_hash") != header.get("config_hash"):
            continue
        tar = folder / SHARD_DIR_NAME / shard
        if verify:
            problem = shard_damage(tar, rec.get("shard_bytes"), rec.get("shard_sha256"))
            if problem:
                damaged.append((shard, ", ".join(s.get("id", "?") for s in rec.get("sequences", [])) or "no sequence",
                                problem))
                continue
        elif not tar.is_file():
            continue
        if rec.get("shard_sha256") is not None:
            digests[shard] = {"bytes": rec.get("shard_bytes"), "sha256": rec["shard_sha256"]}
        finished += 1
        sequences += rec.get("sequences", [])
        skipped += rec.get("skipped", [])
        for reason, n in (rec.get("bad_frame_counts") or {}).items():
            bad_total[reason] = bad_total.get(reason, 0) + int(n)
    if damaged:
        raise DatasetDamaged(damaged_line(folder, damaged, Manifest.from_dict(header, str(header_path))))
    header["sequences"], header["skipped"] = sequences, skipped
    header["bad_frame_counts"] = dict(sorted(bad_total.items()))
    if digests:
        header["shard_digests"] = digests
    header["planned_sequences"] = planned_total
    header["complete"] = finished == len(planned_shards)
    header.setdefault("format_version", FORMAT_VERSION)
    return Manifest.from_dict(header, str(header_path))


# ---------------------------------------------------------------- file digests
def file_digest(path: str | os.PathLike) -> tuple[int, str]:
    """(size in bytes, sha256 hex) of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
            size += len(block)
    return size, h.hexdigest()


def shard_damage(path: str | os.PathLike, size: int | None, sha256: str | None) -> str | None:
    """Why the file at `path` is not the one its writer recorded (`size` bytes, `sha256`), or
    None when it is. What was not recorded is not compared. The size is compared first, so a
    truncated copy is named without reading it. Every producer's done-records and the manifest's
    `shard_digests` hold these two values; generate, convert, merge and validate all ask here."""
    path = Path(path)
    if not path.is_file():
        return "missing"
    actual = path.stat().st_size
    if size is not None and actual != size:
        return f"{actual} bytes, {size} were written (truncated or overwritten)"
    if sha256 is not None and file_digest(path)[1] != sha256:
        return "sha256 differs from the one recorded when it was written (corrupt)"
    return None
