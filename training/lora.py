"""Low-rank adapters (LoRA) for fine-tuning: only the adapters train, the result is a plain model.

    accelerate launch -m training.train --config configs/train/finetune_lora.yaml init=W.safetensors \\
        model.lora.rank=16 model.lora.alpha=32 'model.lora.targets=[decoder.*.attn.*]'

`apply_lora(model, cfg)` replaces every `nn.Linear` whose module name matches one of
`cfg.targets` (fnmatch patterns over names such as `decoder.3.attn.qkv`) by a `LoRALinear`:
the same `weight` / `bias` (frozen, so the state-dict keys of the base model are unchanged)
plus `lora_a` (rank x in, Kaiming-uniform) and `lora_b` (out x rank, zeros: the adapted model
starts equal to the base one), y = x W^T + b + (alpha / rank) (x A^T) B^T. Every other
parameter is frozen. `merge_lora_state_dict` folds the adapters into the weights
(W + alpha / rank * B A) and drops them: the plain model's state dict, which `save_model` /
`load_pretrained` read as any other.

Why not `peft`: it renames the wrapped weights (`base_layer.weight`), so the published key
lists, our checkpoints and the import filter would need a mapping both ways, and it brings
`transformers` with it; the part used here is this page.
"""
from __future__ import annotations

import fnmatch
import math

import torch
import torch.nn.functional as F
from torch import nn

from slamformer.core.config import ConfigError
from training.config import LoRAConfig


class LoRALinear(nn.Linear):
    """An `nn.Linear` with a trainable low-rank update beside its frozen weight."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float) -> None:
        nn.Module.__init__(self)
        self.in_features, self.out_features = base.in_features, base.out_features
        self.weight, self.bias = base.weight, base.bias   # the same Parameters: the same keys, frozen
        self.weight.requires_grad_(False)
        if self.bias is not None:
            self.bias.requires_grad_(False)
        factory = {"device": base.weight.device, "dtype": base.weight.dtype}
        self.lora_a = nn.Parameter(torch.empty(rank, self.in_features, **factory))
        self.lora_b = nn.Parameter(torch.zeros(self.out_features, rank, **factory))
        if self.lora_a.device.type != "meta":
            nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))  # as nn.Linear's own weight
        self.scaling = alpha / rank

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight, self.bias) + F.linear(F.linear(x, self.lora_a), self.lora_b) * self.scaling

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, rank={self.lora_a.shape[0]}, scaling={self.scaling:g}"


def apply_lora(model: nn.Module, cfg: LoRAConfig) -> list[str]:
    """Freeze `model` and put adapters on the matching linear layers, in place; returns their
    names. A `ValueError` when no layer matches (a pattern typo would train nothing)."""
    if cfg.rank < 1:
        raise ValueError(f"model.lora.rank must be >= 1 to apply adapters, got {cfg.rank}")
    for p in model.parameters():
        p.requires_grad_(False)
    names = [n for n, m in model.named_modules()
             if type(m) is nn.Linear and any(fnmatch.fnmatchcase(n, pat) for pat in cfg.targets)]
    if not names:
        raise ValueError(f"model.lora.targets {list(cfg.targets)} match no linear layer of the model "
                         "(names look like decoder.0.attn.qkv, camera_decoder.blocks.0.mlp.fc1)")
    for name in names:
        parent_name, _, child = name.rpartition(".")
        parent = model.get_submodule(parent_name)
        setattr(parent, child, LoRALinear(getattr(parent, child), cfg.rank, cfg.alpha))
    return names


def is_lora_key(key: str) -> bool:
    return key.endswith((".lora_a", ".lora_b"))


@torch.no_grad()
def merge_lora_state_dict(state: dict[str, torch.Tensor], cfg: LoRAConfig) -> dict[str, torch.Tensor]:
    """A state dict with adapters -> the plain model's: W + alpha / rank * B A (in float32,
    cast back to W's dtype), adapter keys dropped. Leaves `state` unchanged."""
    merged = {k: v for k, v in state.items() if not is_lora_key(k)}
    for key in state:
        if key.endswith(".lora_a"):
            prefix = key[: -len("lora_a")]
            a, b, w = state[key], state[prefix + "lora_b"], state[prefix + "weight"]
            merged[prefix + "weight"] = (w.float() + (cfg.alpha / cfg.rank) * (b.float() @ a.float())).to(w.dtype)
    return merged


def set_trainable_parts(model, model_cfg) -> str:
    """What trains, as `training.train` and `training.memory` build the run: with
    `model.lora.rank > 0` the adapters only, else the model minus its `model.freeze_*` parts.
    Returns a line for the log."""
    if model_cfg.lora.rank > 0:
        try:
            names = apply_lora(model, model_cfg.lora)
        except ValueError as exc:
            raise ConfigError(f"key 'model.lora': {exc}") from None
        return (f"LoRA rank {model_cfg.lora.rank}, alpha {model_cfg.lora.alpha:g} on {len(names)} linear layers "
                f"({', '.join(model_cfg.lora.targets)}); every other parameter frozen")
    frozen = model.freeze(encoder=model_cfg.freeze_encoder, register_token=model_cfg.freeze_register_token,
                          camera=model_cfg.freeze_camera_head)
    return f"{len(frozen)} tensors frozen"
