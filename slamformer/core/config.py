"""The one config system used by every CLI: a YAML file plus `key.sub=value` overrides,
validated into a typed dataclass.

    cfg = load_config(DatagenConfig, "configs/datagen/procedural.yaml", ["out=/tmp/d", "seed=3"])

The dataclass is the schema (OmegaConf structured config): an unknown key or a value of the
wrong type is rejected with a `ConfigError` that names the key and where it came from (the YAML
file or the command line). `save_config` writes the resolved config next to a run's output.
A section whose dataclass names a `SHORTHAND` field takes a scalar on the command line for
that field: `viewer=rerun` is `viewer.kind=rerun`.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Sequence, TypeVar

import yaml
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .io import atomic_write_text

T = TypeVar("T")

__all__ = ["ConfigError", "MISSING", "load_config", "save_config", "config_to_dict", "config_hash", "split_overrides"]


class ConfigError(ValueError):
    """A config file or override that does not match its schema."""


def _describe(exc: OmegaConfBaseException) -> str:
    key = getattr(exc, "full_key", None) or getattr(exc, "key", None)
    msg = getattr(exc, "msg", None) or str(exc).splitlines()[0]
    # OmegaConf's messages carry a "full_key: ..." trailer; keep the first line only.
    msg = msg.splitlines()[0]
    return f"key '{key}': {msg}" if key else msg


def split_overrides(args: Sequence[str]) -> list[str]:
    """Check that every item looks like `key=value` (what the CLIs accept after their flags)."""
    out = []
    for a in args:
        if "=" not in a or a.startswith("=") or a.startswith("-"):
            raise ConfigError(f"command line: '{a}' is not an override of the form key.sub=value")
        out.append(a)
    return out


def _open_free_dicts(node) -> None:
    """Struct mode (unknown keys are errors) everywhere except in fields typed as free-form
    dicts (`Dict[str, Any]`, e.g. generator params): their keys are the user's to choose."""
    if isinstance(node, DictConfig):
        if node._metadata.object_type in (None, dict):
            OmegaConf.set_struct(node, False)
        children = [node._get_node(key) for key in node.keys()]
    else:
        children = [node._get_node(i) for i in range(len(node))]
    for child in children:
        if isinstance(child, (DictConfig, ListConfig)) and not child._is_missing() and not child._is_none():
            _open_free_dicts(child)


def _shorthand_key(cfg: DictConfig, key: str, value: Any) -> str:
    """`viewer=rerun` for `viewer.kind=rerun`: a scalar given to a section whose dataclass names
    a SHORTHAND field (class attribute) sets that field; any other key is returned as it is."""
    if isinstance(value, (dict, list)):
        return key
    try:
        node = OmegaConf.select(cfg, key, throw_on_missing=False)
    except OmegaConfBaseException:
        return key
    if isinstance(node, DictConfig):
        field_name = getattr(node._metadata.object_type, "SHORTHAND", None)
        if isinstance(field_name, str):
            return f"{key}.{field_name}"
    return key


def load_config(schema: type[T], path: str | Path | None = None, overrides: Sequence[str] = ()) -> T:
    """Schema defaults <- YAML file <- overrides, validated, returned as a `schema` instance.

    Fields left MISSING (no default, not set) are reported as errors."""
    base = OmegaConf.structured(schema)
    OmegaConf.set_struct(base, True)
    _open_free_dicts(base)
    cfg = base
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: config file not found")
        try:
            file_cfg = OmegaConf.load(path)
        except Exception as exc:  # yaml errors are not OmegaConf errors
            raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
        if not isinstance(file_cfg, DictConfig):
            raise ConfigError(f"{path}: top level must be a mapping, got a list")
        try:
            cfg = OmegaConf.merge(cfg, file_cfg)
        except OmegaConfBaseException as exc:
            raise ConfigError(f"{path}: {_describe(exc)}") from exc
    for item in split_overrides(overrides):
        key, _, text = item.partition("=")
        try:
            # OmegaConf's own grammar types the value ("3" -> int, "[a,b]" -> list); `update`
            # then walks the key, so list indices work (`sources.0.weight=2`).
            value = OmegaConf.from_dotlist([f"v={text}"])["v"]
            if isinstance(value, (DictConfig, ListConfig)):
                value = OmegaConf.to_container(value)
            key = _shorthand_key(cfg, key, value)
            OmegaConf.update(cfg, key, value, merge=True)
        except OmegaConfBaseException as exc:
            raise ConfigError(f"command line: '{item}': {_describe(exc)}") from exc
        except yaml.YAMLError as exc:  # a value that is not YAML, e.g. an unbalanced "[a"
            raise ConfigError(f"command line: '{item}': the value does not parse as YAML "
                              f"({str(exc).splitlines()[0]})") from exc
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        where = f"{path} and command line" if path else "command line"
        raise ConfigError(f"{where}: required key(s) not set: {', '.join(missing)}")
    try:
        return OmegaConf.to_object(cfg)  # type: ignore[return-value]
    except OmegaConfBaseException as exc:
        raise ConfigError(f"{path or 'command line'}: {_describe(exc)}") from exc


def config_to_dict(cfg: Any) -> dict:
    """Plain dict of a config dataclass (nested dataclasses, lists, tuples become lists)."""
    if dataclasses.is_dataclass(cfg):
        return OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)  # type: ignore[return-value]
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    return dict(cfg)


def config_hash(cfg: Any) -> str:
    """Stable short hash of the resolved config (for manifests and run folders)."""
    blob = json.dumps(config_to_dict(cfg), sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def save_config(cfg: Any, path: str | Path) -> Path:
    """Write the resolved config as YAML (atomically); returns the path."""
    path = Path(path)
    atomic_write_text(path, OmegaConf.to_yaml(OmegaConf.create(config_to_dict(cfg))))
    return path
