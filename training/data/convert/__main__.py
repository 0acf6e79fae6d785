"""CLI: `python -m training.data.convert --dataset NAME --root DIR --out DIR [options] [key=value ...]`
or `python -m training.data.convert --config FILE.yaml [key=value ...] [options]`.

The YAML holds the same settings as the flags, by their long names with '_' for '-'
(`dataset`, `root`, `out`, `split`, `workers`, `shard_size_mb`, `limit_scenes` and the
layout's own, e.g. `max_dt`); trailing `key=value` overrides change them, and flags given on the
command line win over both. `--help` together with `--dataset NAME` (or a config naming it) also
lists that layout's own options. Exit codes: 0 done, 1 no sequence converted, 2 bad input (also
an --out folder holding a generated dataset or another producer's manifest.json: nothing is
written), 130 interrupted (a rerun resumes)."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from slamformer.core.config import ConfigError, split_overrides
from slamformer.core.logs import add_logging_args, setup_logging

from . import CONVERTERS, ConvertError, convert_dataset, converter_class

log = logging.getLogger("training.data.convert")
REQUIRED = ("dataset", "root", "out")


def build_parser(dataset: str | None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.data.convert",
                                description="Convert a real dataset's published layout into shards + manifest.json.")
    p.add_argument("--config", default=None, help="YAML with any of the settings below (flags win over it)")
    p.add_argument("--dataset", choices=sorted(CONVERTERS),
                   help="the layout (required, here or in --config); `tum`, `sevenscenes` and `replica` are the "
                        "evaluation benchmarks, `folder` and `tum` the generic fine-tuning layouts")
    p.add_argument("--root", help="the dataset's root folder (layout: see the converter module; required)")
    p.add_argument("--out", help="output dataset folder (manifest.json, shards/); one per split (required)")
    p.add_argument("--split", default="train", help="split to convert (default train)")
    p.add_argument("--workers", type=int, default=1, help="processes, one shard each at a time (default 1)")
    p.add_argument("--shard-size-mb", type=float, default=512.0, help="shard size limit, estimated from the source files")
    p.add_argument("--limit-scenes", type=int, default=None, help="convert only the first K scenes (smoke runs)")
    p.add_argument("overrides", nargs="*", help="key=value settings (as in --config), e.g. workers=4 max_dt=0.03")
    add_logging_args(p)
    if dataset in CONVERTERS:
        group = p.add_argument_group(f"{dataset} options")
        converter_class(dataset).add_arguments(group)
    return p


def _config_settings(path: str | None, overrides: list[str]) -> dict:
    """Settings from the YAML file and the key=value overrides (YAML-typed values)."""
    from omegaconf import DictConfig, OmegaConf

    settings: dict = {}
    if path is not None:
        if not Path(path).is_file():
            raise ConfigError(f"{path}: config file not found")
        try:
            loaded = OmegaConf.load(path)
        except Exception as exc:  # yaml errors are not OmegaConf errors
            raise ConfigError(f"{path}: not valid YAML: {exc}") from None
        if not isinstance(loaded, DictConfig):
            raise ConfigError(f"{path}: top level must be a mapping")
        settings.update({str(k): v for k, v in OmegaConf.to_container(loaded).items()})
    for item in split_overrides(overrides):
        key, _, text = item.partition("=")
        settings[key.replace("-", "_")] = OmegaConf.from_dotlist([f"v={text}"])["v"]
    return settings


def _apply(parser: argparse.ArgumentParser, settings: dict, where: str) -> None:
    """Make `settings` the parser's defaults (so flags on the command line win), checking each
    key and typing each value as its flag would."""
    # argparse lists its actions only in this attribute (stable since Python 3.2)
    actions = {a.dest: a for a in parser._actions if a.dest not in ("help", "config", "overrides")}
    defaults = {}
    for key, value in settings.items():
        action = actions.get(key)
        if action is None:
            raise ConfigError(f"{where}: unknown key '{key}'; known: {', '.join(sorted(actions))}")
        if action.nargs == 0:  # a switch (store_true / store_false)
            if not isinstance(value, bool):
                raise ConfigError(f"{where}: key '{key}' must be true or false, got {value!r}")
        elif value is not None and action.type is not None:
            try:
                value = action.type(value if isinstance(value, str) else str(value))
            except (TypeError, ValueError):
                raise ConfigError(f"{where}: key '{key}': {value!r} is not a valid {action.type.__name__}") from None
        if action.choices is not None and value not in action.choices:
            raise ConfigError(f"{where}: key '{key}': {value!r} is not one of {sorted(action.choices)}")
        defaults[key] = value
    parser.set_defaults(**defaults)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("\ninterrupted: finished shards are kept, rerun the same command to resume", file=sys.stderr)
        return 130
    except (ConvertError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # an output path that is a file, a read-only folder
        print(f"error: {exc.filename or ''}{': ' if exc.filename else ''}{exc.strerror or exc}", file=sys.stderr)
        return 2


def _main(argv: list[str]) -> int:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--dataset")
    pre.add_argument("--config")
    known, rest = pre.parse_known_args(argv)
    overrides = [a for a in rest if "=" in a and not a.startswith("-")]
    settings = _config_settings(known.config, overrides)
    dataset = known.dataset or settings.get("dataset")
    parser = build_parser(dataset if isinstance(dataset, str) else None)
    _apply(parser, settings, known.config or "command line")
    args = parser.parse_intermixed_args(argv)
    setup_logging(args.quiet, args.verbose)
    missing = [k for k in REQUIRED if getattr(args, k) in (None, "")]
    if missing:
        parser.error(f"required (as --{missing[0]} or in --config): {', '.join(missing)}")
    common = {"config", "overrides", "dataset", "root", "out", "split", "workers", "shard_size_mb", "limit_scenes",
              "quiet", "verbose"}
    options = {k: v for k, v in vars(args).items() if k not in common}
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConvertError(f"{out}: --out is a file, not a folder")
    manifest = convert_dataset(args.dataset, args.root, args.out, split=args.split, workers=args.workers,
                               shard_size_mb=args.shard_size_mb, limit_scenes=args.limit_scenes, **options)
    if not manifest["sequences"]:
        reasons = sorted({s["reason"] for s in manifest["skipped"]})[:3]
        log.error("%s: no sequence was converted%s", args.out, f" ({'; '.join(reasons)})" if reasons else "")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
