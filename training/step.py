"""One training iteration of SLAM-Former, as published: the three attention modes chained.

    outputs = ThreeModeStep(model)(images)         # {"causal": o1, "mixed": o2, "full": o3}
    total, logs = three_mode_loss(outputs, batch, loss_cfg)

1. causal (frontend): all N views, the causal global mask;
2. mixed: frames [0, N//2) enter as mode 1's map tokens (their block -2 half), frames
   [N//2, N) as fresh image tokens;
3. full (backend): mode 1's map tokens for [0, N//2) and mode 2's for [N//2, N), no mask.
Nothing is detached: the mode-2 and mode-3 losses back-propagate into the earlier passes
(OFFICIAL_TRAINING.md section 1). The three passes run inside one `forward`, so DDP sees one
forward per backward. Also here: the published weight-decay groups and LR schedule.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from slamformer.model import SLAMFormer, full_mode_input


class ThreeModeStep(nn.Module):
    """The training forward: the wrapped network's three modes on one batch of images."""

    def __init__(self, model: SLAMFormer) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> dict[str, dict]:
        """images (B, N, 3, H, W) in [0, 1] -> {"causal", "mixed", "full"} model output dicts."""
        causal = self.model(images, mode="causal")
        mixed = self.model(images, mode="mixed", map_tokens=causal["map_tokens"])
        full = self.model(mode="full", map_tokens=full_mode_input(causal["map_tokens"], mixed["map_tokens"]),
                          image_size=tuple(images.shape[-2:]))
        return {"causal": causal, "mixed": mixed, "full": full}


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """The published groups (misc.py:542-610): decay on trainable weights with ndim > 1 not
    named *.bias; none on biases and 1-D parameters (norms, LayerScale). Frozen parameters
    are left out of the optimizer."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay, "group": "decay"},
            {"params": no_decay, "weight_decay": 0.0, "group": "no_decay"}]


def learning_rate(epoch: float, lr: float, min_lr: float, warmup_epochs: float, total_epochs: float) -> float:
    """The published schedule at fractional epoch `epoch` (misc.py:613-635): linear warmup to
    `lr` over `warmup_epochs`, then half a cosine from `lr` to `min_lr` at `total_epochs`."""
    if epoch < warmup_epochs:
        return lr * epoch / warmup_epochs
    span = max(total_epochs - warmup_epochs, 1e-12)
    progress = min((epoch - warmup_epochs) / span, 1.0)
    return min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * progress))
