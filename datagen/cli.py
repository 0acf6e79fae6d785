"""Command line of the data generator (`python -m datagen <command> ...`). Torch-free.

    python -m datagen generate --config configs/datagen/procedural.yaml out=DIR [key=value ...]
                               [--workers N] [--shard-index i --num-shards n] [--retry-skipped]
    python -m datagen inspect DATASET [--max-sequences N]
    python -m datagen validate DATASET [--max-sequences N]
    python -m datagen merge DATASET      # rebuild manifest.json from the sequence records
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from slamformer.core.config import ConfigError, load_config
from slamformer.core.logs import add_logging_args, setup_logging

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
    t = manifest["totals"]
    log.info("%s: %d sequences, %d frames, %d skipped%s", cfg.out, t["sequences"], t["frames"],
             sum(len(s["sequences"]) for s in manifest["skipped"]),
             "" if manifest["complete"] else " (incomplete: rerun to finish)")
    for err in manifest.get("errors", []):
        log.error("sequence %s failed: %s (rerun to retry)", err["sequence"], err["reason"])
    return 1 if manifest.get("errors") else 0


def _dataset_command(name, argv) -> int:
    p = argparse.ArgumentParser(prog=f"python -m datagen {name}")
    p.add_argument("dataset", help="dataset folder (holds manifest.json)")
    if name in ("inspect", "validate"):
        p.add_argument("--max-sequences", type=int, default=0, help="only the first N sequences (0 = all)")
    if name == "inspect":
        p.add_argument("--out", default=None, help="folder for the PNGs (default DATASET/inspect)")
    add_logging_args(p)
    args = p.parse_args(argv)
    setup_logging(args.quiet, args.verbose)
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
    from .generate import merge_records

    merge_records(args.dataset)
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    try:
        if argv[0] == "generate":
            return _generate(argv[1:])
        return _dataset_command(argv[0], argv[1:])
    except (ConfigError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
