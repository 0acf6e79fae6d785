"""Logging and progress conventions shared by every CLI.

- one logger per module: `log = logging.getLogger(__name__)`;
- `add_logging_args(parser)` gives every CLI `--quiet` (warnings only, no progress bars) and
  `--verbose` (debug); `setup_logging(args)` applies them;
- `progress(iterable, ...)` is tqdm on long loops, silenced by `--quiet`.
"""
from __future__ import annotations

import argparse
import logging
import sys
from typing import Iterable, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")

_QUIET = False


def add_logging_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quiet", action="store_true", help="only warnings; no progress bars")
    parser.add_argument("--verbose", action="store_true", help="debug logging")


def setup_logging(quiet: bool = False, verbose: bool = False) -> None:
    """Configure the root logger once for a CLI process (idempotent)."""
    global _QUIET
    _QUIET = quiet
    level = logging.WARNING if quiet else (logging.DEBUG if verbose else logging.INFO)
    logging.basicConfig(
        level=level,
        format="%(asctime)s %(levelname).1s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
        force=True,
    )


def progress_enabled() -> bool:
    return not _QUIET


def progress(iterable: Iterable[T] | None = None, desc: str | None = None, total: int | None = None, **kwargs) -> tqdm:
    """tqdm with the project's defaults; disabled under --quiet."""
    kwargs.setdefault("dynamic_ncols", True)
    kwargs.setdefault("leave", False)
    disable = bool(kwargs.pop("disable", False)) or _QUIET
    return tqdm(iterable, desc=desc, total=total, disable=disable, **kwargs)
