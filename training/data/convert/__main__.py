"""CLI: `python -m training.data.convert --dataset NAME --root DIR --out DIR [options]`.

`--help` together with `--dataset NAME` also lists that layout's own options."""
from __future__ import annotations

import argparse
import logging
import sys

from slamformer.core.logs import add_logging_args, setup_logging

from . import CONVERTERS, ConvertError, convert_dataset, converter_class

log = logging.getLogger("training.data.convert")


def build_parser(dataset: str | None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.data.convert",
                                description="Convert a real dataset's published layout into shards + manifest.json.")
    p.add_argument("--dataset", required=True, choices=sorted(CONVERTERS))
    p.add_argument("--root", required=True, help="the dataset's root folder (layout: see the converter module)")
    p.add_argument("--out", required=True, help="output dataset folder (manifest.json, shards/); one per split")
    p.add_argument("--split", default="train", help="split to convert (default train)")
    p.add_argument("--workers", type=int, default=1, help="processes, one shard each at a time (default 1)")
    p.add_argument("--shard-size-mb", type=float, default=512.0, help="shard size limit, estimated from the source files")
    p.add_argument("--limit-scenes", type=int, default=None, help="convert only the first K scenes (smoke runs)")
    add_logging_args(p)
    if dataset in CONVERTERS:
        group = p.add_argument_group(f"{dataset} options")
        converter_class(dataset).add_arguments(group)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--dataset")
    dataset = pre.parse_known_args(argv)[0].dataset
    args = build_parser(dataset).parse_args(argv)
    setup_logging(args.quiet, args.verbose)
    common = {"dataset", "root", "out", "split", "workers", "shard_size_mb", "limit_scenes", "quiet", "verbose"}
    options = {k: v for k, v in vars(args).items() if k not in common}
    try:
        manifest = convert_dataset(args.dataset, args.root, args.out, split=args.split, workers=args.workers,
                                   shard_size_mb=args.shard_size_mb, limit_scenes=args.limit_scenes, **options)
    except ConvertError as exc:
        log.error("%s", exc)
        return 2
    return 0 if manifest["sequences"] else 1


if __name__ == "__main__":
    sys.exit(main())
