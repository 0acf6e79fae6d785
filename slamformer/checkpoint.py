"""Import published SLAM-Former / Pi3 checkpoints (and our own) into `SLAMFormer`, strictly.

Containers: torch files (`.pth`, `.pt`, `checkpoint-10.pth.model`; `{"model": sd}` or a bare
state dict) read with `torch.load(weights_only=True)`, and `.safetensors` (Pi3, and our own
`save_model` output, which records the model config in the file's metadata). A trainer
checkpoint folder (`accelerator.save_state`) loads through the `model.safetensors` inside it.
Loading never executes code from the file: pickles carrying arbitrary objects are refused.
Every key rename lives in `checkpoint_filter_fn`. The head variant (linear point head v1 /
conv point head V1.1) is detected from the keys, the size (tiny / small / large) from the
metadata or else the tensor shapes. Anything missing, unexpected or of the wrong shape raises
`CheckpointError` naming the file; there is no partial load.
Imports torch and safetensors; never `datagen` or `training`.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

log = logging.getLogger(__name__)

CONV_HEAD_KEY = "point_head.upsample_blocks.0.0.0.weight"
LINEAR_HEAD_KEY = "point_head.proj.weight"
# Prefixes added by wrappers around the saved model: DDP (`module.`), torch.compile (`_orig_mod.`).
STRIP_PREFIXES = ("module.", "_orig_mod.")
# The trainer's three-mode wrapper (`training.step.ThreeModeStep`) holds the network as `.model`:
# its accelerate checkpoints prefix every key with this; stripped only when every key has it.
WRAPPER_PREFIX = "model."
METADATA_FORMAT = "slamformer-pipeline"

# Keys of stock DINOv2 weights that this network does not have.
DROP_KEYS = ("encoder.mask_token",)


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded: unreadable, unsafe, or not this network."""


@dataclass
class LoadReport:
    path: str
    container: str = ""
    head_variant: str = ""
    size: str = ""
    renamed: list[tuple[str, str]] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple, tuple]] = field(default_factory=list)

    def summary(self) -> str:
        def few(items, n=8):
            items = list(items)
            return ", ".join(map(str, items[:n])) + (f" ... (+{len(items) - n})" if len(items) > n else "")
        renamed_prefixes = sorted({old[: len(old) - len(new)] for old, new in self.renamed})
        parts = [f"{self.path}: {self.container}, {self.size or 'custom-size'} model, {self.head_variant} point head",
                 f"renamed {len(self.renamed)} (stripped {renamed_prefixes or 'nothing'})",
                 f"dropped {len(self.dropped)}" + (f" ({few(self.dropped)})" if self.dropped else ""),
                 f"missing {len(self.missing)}" + (f" ({few(self.missing)})" if self.missing else ""),
                 f"unexpected {len(self.unexpected)}" + (f" ({few(self.unexpected)})" if self.unexpected else "")]
        if self.mismatched:
            shapes = [f"{k}: file {a} vs model {b}" for k, a, b in self.mismatched]
            parts.append(f"shape mismatch {len(self.mismatched)} ({few(shapes, 4)})")
        return "; ".join(parts)


def _sniff_container(path: Path) -> str:
    with open(path, "rb") as f:
        head = f.read(16)
    if head[:4] == b"PK\x03\x04" or head[:1] == b"\x80":
        return "torch"
    if len(head) >= 9 and head[8:9] == b"{":
        return "safetensors"
    if path.suffix == ".safetensors":
        return "safetensors"
    raise CheckpointError(f"{path}: not a torch (zip/pickle) or safetensors file")


def resolve_checkpoint_path(path: str | Path) -> Path:
    """The weights file for `path`: the file itself, or the `model.safetensors` of a trainer
    checkpoint folder; a clear error for anything else."""
    path = Path(path)
    if path.is_dir():
        inner = path / "model.safetensors"
        if inner.is_file():
            return inner
        raise CheckpointError(f"{path}: is a directory, not a checkpoint file (and holds no model.safetensors); "
                              "give the .pth / .safetensors file")
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    return path


def read_metadata(path: str | Path) -> dict[str, str]:
    """The string metadata of a safetensors file ({} for torch files or files without any)."""
    path = resolve_checkpoint_path(path)
    if _sniff_container(path) != "safetensors":
        return {}
    from safetensors import safe_open
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except Exception as e:
        raise CheckpointError(f"{path}: unreadable safetensors file ({type(e).__name__}: {e})") from e


def read_state_dict(path: str | Path) -> tuple[dict[str, torch.Tensor], str]:
    """Read a state dict without executing code from the file. Returns (state_dict, container)."""
    path = resolve_checkpoint_path(path)
    container = _sniff_container(path)
    if container == "safetensors":
        from safetensors.torch import load_file
        try:
            return load_file(str(path), device="cpu"), container
        except Exception as e:  # safetensors raises its own error type for truncated/corrupt files
            raise CheckpointError(f"{path}: unreadable safetensors file ({type(e).__name__}: {e})") from e
    try:
        # argparse.Namespace (training args saved beside the weights) is plain data: allow it.
        with torch.serialization.safe_globals([argparse.Namespace]):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        if "weights_only" in str(e) or "Unsupported global" in str(e) or "UnpicklingError" in type(e).__name__:
            raise CheckpointError(f"{path}: refused, the pickle holds objects other than tensors and plain "
                                  f"containers (loading it could execute code): {str(e).splitlines()[0]}") from e
        raise CheckpointError(f"{path}: unreadable torch checkpoint ({type(e).__name__}: "
                              f"{str(e).splitlines()[0] if str(e) else ''})") from e
    if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
        obj = obj["model"]
    if not isinstance(obj, dict) or not obj:
        raise CheckpointError(f"{path}: expected a state dict or {{'model': state_dict}}, got {type(obj).__name__}")
    bad = [k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{path}: not a state dict, non-tensor entries: {bad[:5]}")
    return obj, container


def detect_head_variant(state_dict: dict) -> str:
    """'conv' (V1.1 MoGe-style point head) or 'linear' (v1 / Pi3), from the keys."""
    keys = {k.split(".", 1)[1] if k.startswith(STRIP_PREFIXES) else k for k in state_dict}
    if CONV_HEAD_KEY in keys:
        return "conv"
    if LINEAR_HEAD_KEY in keys:
        return "linear"
    raise CheckpointError("no point head in the checkpoint (neither "
                          f"{LINEAR_HEAD_KEY!r} nor {CONV_HEAD_KEY!r})")


def checkpoint_filter_fn(state_dict: dict, model: nn.Module | None = None,
                         report: LoadReport | None = None) -> dict[str, torch.Tensor]:
    """Every key rename from published checkpoints to this model, in one place.

    - strip the trainer wrapper's `model.` (when every key has it), then wrapper prefixes
      (`module.` from DDP, `_orig_mod.` from torch.compile), repeatedly;
    - drop `encoder.mask_token` (stock DINOv2; deleted in the published network).
    The published SLAM-Former v1 / V1.1 and Pi3 layouts need nothing else. `model` is
    accepted for timm-style symmetry (renames that depend on the target model go here)."""
    out = {}
    wrapped = bool(state_dict) and all(k.startswith(WRAPPER_PREFIX) for k in state_dict)
    for key, value in state_dict.items():
        new = key[len(WRAPPER_PREFIX):] if wrapped else key
        while new.startswith(STRIP_PREFIXES):
            new = new.split(".", 1)[1]
        if new in DROP_KEYS:
            if report is not None:
                report.dropped.append(key)
            continue
        if new != key and report is not None:
            report.renamed.append((key, new))
        if new in out:
            raise CheckpointError(f"key {new!r} appears twice after renaming (from {key!r})")
        out[new] = value
    return out


def _compare(state_dict: dict, model: nn.Module, report: LoadReport) -> None:
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    report.missing = [k for k in expected if k not in state_dict]
    report.unexpected = [k for k in state_dict if k not in expected]
    report.mismatched = [(k, tuple(state_dict[k].shape), expected[k]) for k in expected
                         if k in state_dict and tuple(state_dict[k].shape) != expected[k]]


def _expected_shapes(size: str, conv: bool) -> dict[str, tuple]:
    from slamformer.model import SLAMFormer, SLAMFormerConfig

    key = (size, conv)
    if key not in _SHAPES:
        with torch.device("meta"):
            m = SLAMFormer(SLAMFormerConfig.named(size, conv_point_head=conv))
        _SHAPES[key] = {k: tuple(v.shape) for k, v in m.state_dict().items()}
    return _SHAPES[key]


_SHAPES: dict[tuple[str, bool], dict[str, tuple]] = {}


def infer_size(state_dict: dict, conv: bool) -> str | None:
    """The named size (tiny / small / large) whose keys and shapes the state dict has exactly."""
    from slamformer.model import SIZES, SLAMFormerConfig

    shapes = {k: tuple(v.shape) for k, v in state_dict.items()}
    register = shapes.get("register_token")
    for size in SIZES:
        # a decoder of another width cannot match: skip building that size (large: 1.3 s on meta)
        if register is not None and register[-1:] != (SLAMFormerConfig.named(size).dim,):
            continue
        if _expected_shapes(size, conv) == shapes:
            return size
    return None


def config_metadata(config) -> dict[str, str]:
    """safetensors metadata recording a model's config (and its named size, if it is one)."""
    from slamformer.model import SIZES, SLAMFormerConfig

    fields = dataclasses.asdict(config)
    size = next((n for n in SIZES if dataclasses.asdict(SLAMFormerConfig.named(n, conv_point_head=config.conv_point_head,
                                                                             attn_impl=config.attn_impl)) == fields), "")
    return {"format": METADATA_FORMAT, "slamformer_config": json.dumps(fields), "size": size,
            "head_variant": "conv" if config.conv_point_head else "linear"}


def config_from_metadata(meta: dict[str, str], path) -> "SLAMFormerConfig | None":
    from slamformer.model import SLAMFormerConfig

    if meta.get("format") != METADATA_FORMAT or "slamformer_config" not in meta:
        return None
    try:
        fields = json.loads(meta["slamformer_config"])
        known = {f.name: f for f in dataclasses.fields(SLAMFormerConfig)}
        fields = {k: (tuple(v) if isinstance(v, list) else v) for k, v in fields.items() if k in known}
        return SLAMFormerConfig(**fields)
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: unreadable model config in the file's metadata ({e})") from e


def non_finite_tensors(tensors) -> list[str]:
    """Names of the floating-point tensors holding a NaN or inf, of a state dict or of
    `named_parameters()` (the loaders' and the trainer's check before trusting weights)."""
    items = tensors.items() if isinstance(tensors, dict) else tensors
    return [k for k, v in items if v.is_floating_point() and not torch.isfinite(v).all()]


def check_written_safetensors(path: str | Path) -> None:
    """OSError unless `path` is as long as its header says: a last check that what was written
    (by `safetensors.save_file`, or copied) is whole before it is hashed or renamed into place."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(8)
        n = int.from_bytes(head, "little") if len(head) == 8 else -1
        header = json.loads(f.read(n)) if 0 < n < 1 << 30 else None
    if not isinstance(header, dict):
        raise OSError(f"{path}: written short (no complete safetensors header); is the disk full?")
    end = max((v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"), default=0)
    size = path.stat().st_size
    if size != 8 + n + end:
        raise OSError(f"{path}: written short ({size} of {8 + n + end} bytes); is the disk full?")


def write_safetensors(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> Path:
    """`safetensors.torch.save_file`, atomically and byte-for-byte reproducible: the library
    writes its metadata in hash-map order, different on every call, so two identical runs gave
    files that differ; here the metadata keys are sorted (tensor entries already are) and the
    data copied after the rewritten header in chunks (a large model is not held twice)."""
    from safetensors.torch import save_file

    from slamformer.core.io import atomic_path

    path = Path(path)
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    with atomic_path(path) as tmp:
        raw = tmp.with_name(tmp.name + ".raw")
        try:
            save_file(tensors, str(raw), metadata=metadata)
            check_written_safetensors(raw)
            with open(raw, "rb") as src, open(tmp, "wb") as dst:
                n = int.from_bytes(src.read(8), "little")
                header = json.loads(src.read(n))
                if "__metadata__" in header:
                    header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
                text = json.dumps(header, separators=(",", ":")).encode()
                text += b" " * (-len(text) % 8)  # the format's 8-byte alignment of the data
                dst.write(len(text).to_bytes(8, "little") + text)
                while block := src.read(1 << 24):
                    dst.write(block)
            check_written_safetensors(tmp)
        finally:
            raw.unlink(missing_ok=True)
    return path


def save_model(model: nn.Module, path: str | Path, state_dict: dict[str, torch.Tensor] | None = None) -> Path:
    """Write a model's weights as safetensors (atomically, reproducibly) with its config in the
    metadata, so `load_pretrained(path)` rebuilds it with no other argument, whatever its size.
    `state_dict`: the weights to write instead of `model.state_dict()` (e.g. gathered whole from
    a sharded model's parts)."""
    return write_safetensors(path, model.state_dict() if state_dict is None else state_dict,
                             metadata=config_metadata(model.config))


def load_pretrained(path: str | Path, model: nn.Module | None = None, size: str | None = None,
                    dtype: torch.dtype = torch.float32, **config_overrides):
    """Load a checkpoint strictly. Returns (model, LoadReport).

    With `model=None` a `SLAMFormer` is built (on the meta device, then the weights are
    assigned, so a large model is never held twice) with the detected point-head variant and
    the size recorded in the file (`save_model`) or recognised from its shapes; `size` names
    the expected one (an error naming the size found if it differs). A given model must
    already have the matching variant and sizes. `config_overrides` (e.g. attn_impl) apply
    on top of the file's config."""
    from slamformer.model import SLAMFormer, SLAMFormerConfig

    report = LoadReport(path=str(path))
    raw, report.container = read_state_dict(path)
    state_dict = checkpoint_filter_fn(raw, model, report)
    non_finite = non_finite_tensors(state_dict)
    if non_finite:
        raise CheckpointError(f"{path}: NaN or inf in {len(non_finite)} tensor(s) ({', '.join(non_finite[:4])}"
                              f"{', ...' if len(non_finite) > 4 else ''}): the file is damaged or its run diverged; "
                              "nothing loaded")
    try:
        report.head_variant = detect_head_variant(state_dict)
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from None
    conv = report.head_variant == "conv"
    if model is None:
        recorded = config_from_metadata(read_metadata(path), path) if report.container == "safetensors" else None
        found = infer_size(state_dict, conv)
        if size is not None and found is not None and found != size:
            raise CheckpointError(f"{path}: holds a '{found}' SLAM-Former, not '{size}' "
                                  f"(pass size='{found}', or leave size out to take it from the file)")
        if recorded is not None and size is None:
            config = dataclasses.replace(recorded, **config_overrides)
        elif size is not None or found is not None:
            config = SLAMFormerConfig.named(size or found, conv_point_head=conv, **config_overrides)
        else:
            raise CheckpointError(f"{path}: its shapes match no named SLAM-Former size (tiny / small / large) "
                                  f"and it records no config; {_shape_hint(state_dict)}")
        report.size = found or (size or "")
        with torch.device("meta"):
            target = SLAMFormer(config)
    else:
        target = model
        if getattr(getattr(model, "config", None), "conv_point_head", conv) != conv:
            raise CheckpointError(f"{path}: checkpoint has the {report.head_variant} point head, the "
                                  f"given model the other one (set conv_point_head={conv})")
    _compare(state_dict, target, report)
    if report.missing or report.unexpected or report.mismatched:
        raise CheckpointError(f"{path}: does not match the model, nothing loaded. {report.summary()}")
    if model is None:
        target.load_state_dict(state_dict, strict=True, assign=True)
        target = target.to(dtype)
    else:
        target.load_state_dict(state_dict, strict=True)
    log.info("loaded %s", report.summary())
    return target, report


def _shape_hint(state_dict: dict) -> str:
    reg = state_dict.get("register_token")
    blocks = {k.split(".")[1] for k in state_dict if k.startswith("decoder.") and k.split(".")[1].isdigit()}
    width = tuple(reg.shape)[-1] if reg is not None else "?"
    return f"found decoder width {width} and {len(blocks)} decoder blocks"
