"""Command line of the data generator (`python -m datagen <command> ...`). Torch-free.

    python -m datagen generate --config configs/datagen/procedural.yaml out=DIR [key=value ...]
                               [--workers N] [--shard-index i --num-shards n] [--retry-skipped]
    python -m datagen inspect DATASET [--max-sequences N] [--out DIR]
    python -m datagen inspect DATASET --viewer [spawn|serve|connect] [--save PATH.rrd] [--sequence ID ...]
    python -m datagen validate DATASET [--max-sequences N]
    python -m datagen merge DATASET      # rebuild manifest.json from the records (generated or converted)

A finished dataset is only read by a rerun of generate with its config, by merge (when the
manifest there is already the one the records give), validate and inspect --out DIR: it may
lie on read-only storage, also at another path than where it was generated.

Exit codes: 0 done (also when nothing needed doing: then nothing is written); 1 an incomplete
or empty result (the log says what and why; a rerun retries what can be retried), a dataset
that fails validation, or a merge over a finished shard that is missing or damaged (one line
naming it; the manifest is left as it was); 2 a config, environment or usage problem, e.g. an
output folder holding another dataset, or a dataset folder that has to be written but is on
read-only storage or not writable (one line naming the folder, nothing written); 130
interrupted (generate: a rerun resumes).
"""
from __future__ import annotations

import argparse
import logging
import sys
from collections import Counter
from pathlib import Path

from slamformer.core.config import ConfigError, load_config
from slamformer.core.logs import add_logging_args, setup_logging

from .manifest import DatasetDamaged, DatasetNotWritable

log = logging.getLogger(__name__)

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "datagen" / "procedural.yaml"
COMMANDS = ("generate", "inspect", "validate", "merge")


def _generate(argv) -> int:
    p = argparse.ArgumentParser(prog="python -m datagen generate",
                                description="Generate perturbed multi-room RGB-D sequences as WebDataset shards.")
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML under configs/datagen/ (default: procedural)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (one scene each at a time)")
    p.add_argument("--shard-index", type=int, default=0, help="this array job's index (scenes i %% n == index)")
    p.add_argument("--num-shards", type=int, default=1, help="number of array jobs splitting the scene list")
    p.add_argument("--retry-skipped", action="store_true", help="retry sequences recorded as skipped")
    p.add_argument("overrides", nargs="*", help="key.sub=value config overrides; out=DIR is required")
    add_logging_args(p)
    args = p.parse_intermixed_args(argv)
    setup_logging(args.quiet, args.verbose)
    from .config import DatagenConfig
    from .generate import generate

    cfg = load_config(DatagenConfig, args.config, args.overrides)
    manifest = generate(cfg, workers=args.workers, shard_index=args.shard_index, num_shards=args.num_shards,
                        retry_skipped=args.retry_skipped)
    return report_generation(cfg.out, manifest)


def report_generation(out, manifest: dict) -> int:
    """Log what a generate run left in `out`; the exit code: 0 only when every sequence is
    generated or skipped for a property of its scene, and at least one sequence exists."""
    t = manifest["totals"]
    skipped = manifest["skipped"]
    retried = [s for s in skipped if s["retried"]]
    log.info("%s: %d sequences, %d frames, %d skipped%s", out, t["sequences"], t["frames"], len(skipped),
             "" if manifest["complete"] else " (incomplete: rerun to finish)")
    for reason, n in Counter(s["reason"] for s in skipped if not s["retried"]).most_common():
        log.warning("%d sequence(s) skipped: %s", n, reason)
    for reason, n in Counter(s["reason"] for s in retried).most_common():
        log.error("%d sequence(s) not generated (a rerun retries them): %s", n, reason)
    for err in manifest["errors"]:
        log.error("sequence %s failed: %s (rerun to retry)", err["sequence_id"], err["reason"])
    if t["sequences"] == 0:
        reasons = Counter(s["reason"] for s in skipped) + Counter(e["reason"] for e in manifest["errors"])
        why = "; ".join(f"{n} x {r}" for r, n in reasons.most_common(3)) or "no scenes or trajectories were planned"
        print(f"error: {out}: no sequences were generated ({why})", file=sys.stderr)
        return 1
    return 1 if manifest["errors"] or retried else 0


def _dataset_command(name, argv) -> int:
    p = argparse.ArgumentParser(prog=f"python -m datagen {name}")
    p.add_argument("dataset", help="dataset folder (holds manifest.json; may be read-only, except for inspect "
                                   "without --out and for a merge that changes the manifest)")
    if name in ("inspect", "validate"):
        p.add_argument("--max-sequences", type=int, default=0, help="only the first N sequences (0 = all)")
    if name == "inspect":
        p.add_argument("--out", default=None, help="folder for the PNGs and summaries (default DATASET/inspect; "
                                                  "give one for a dataset on read-only storage)")
        v = p.add_argument_group("viewer (rerun, the viz extra; instead of the PNGs, writes nothing into DATASET)")
        v.add_argument("--viewer", nargs="?", const="auto", default=None, choices=("auto", "spawn", "serve", "connect"),
                       help="show the sequences in rerun: planned and perturbed poses, frames, depth, the scene mesh. "
                            "auto (default): a viewer window where there is a display; serve: a web viewer; "
                            "connect: a running viewer (--viewer-url)")
        v.add_argument("--save", default=None, metavar="PATH.rrd", help="write the recording there (implies --viewer; "
                                                                        "open it later with: rerun PATH.rrd)")
        v.add_argument("--viewer-url", default="", help="--viewer connect: the viewer's gRPC URL "
                                                        "(default rerun+http://127.0.0.1:9876/proxy)")
        v.add_argument("--sequence", action="append", default=[], metavar="ID", help="only this sequence (repeatable)")
        v.add_argument("--no-mesh", action="store_true", help="leave the scene mesh out (HM3D meshes are large)")
    add_logging_args(p)
    args = p.parse_args(argv)
    setup_logging(args.quiet, args.verbose)
    if name == "inspect" and (args.viewer or args.save):
        from .viewer import show_dataset

        show_dataset(args.dataset, save=args.save or "", live=args.viewer or "off", url=args.viewer_url,
                     sequences=args.sequence, max_sequences=args.max_sequences, mesh=not args.no_mesh)
        return 0
    if name == "inspect":
        from .inspect import inspect_dataset

        inspect_dataset(args.dataset, out_dir=args.out, max_sequences=args.max_sequences)
        return 0
    if name == "validate":
        from .validate import validate_dataset

        problems = validate_dataset(args.dataset, max_sequences=args.max_sequences)
        for prob in problems:
            print(f"FAIL {prob}", file=sys.stderr)
        print(f"{args.dataset}: {'OK' if not problems else f'{len(problems)} problem(s)'}")
        return 1 if problems else 0
    from . import manifest as manifest_mod

    folder = Path(args.dataset)
    if manifest_mod.is_converted(folder):  # made by training.data.convert
        manifest = manifest_mod.merge_converted(folder, verify=True)
        manifest_mod.check_nothing_lost(folder, manifest)
        written = manifest_mod.write(folder, manifest)
        manifest = manifest.to_dict()
    elif (folder / "config.yaml").is_file():  # made by datagen generate
        from .generate import merge_records

        manifest, written = merge_records(folder)
    else:
        raise ValueError(f"{folder}: not a dataset folder made by 'datagen generate' (config.yaml) or by "
                         "training.data.convert (convert/header.json)")
    t = manifest["totals"]
    print(f"{folder}: {t['sequences']} sequences, {t['frames']} frames in {t['shards']} shards"
          + ("" if manifest["complete"] else " (incomplete)")
          + ("; manifest.json written" if written else
             "; nothing needed doing (manifest.json already holds this manifest), nothing written"))
    return 0 if t["sequences"] else 1


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    try:
        if argv[0] == "generate":
            return _generate(argv[1:])
        return _dataset_command(argv[0], argv[1:])
    except KeyboardInterrupt:
        resume = ": finished sequences are kept, rerun the same command to resume" if argv[0] == "generate" else ""
        print(f"\ninterrupted{resume}", file=sys.stderr)
        return 130
    except DatasetDamaged as exc:  # merge: a finished shard missing or damaged, nothing written
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except DatasetNotWritable as exc:  # something has to be written where storage refuses it
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # an output path that is a file, a read-only folder, a missing root
        print(f"error: {exc.filename or ''}{': ' if exc.filename else ''}{exc.strerror or exc}", file=sys.stderr)
        return 2
