"""KV pruning of the backend (DivPrune, as published in sf.py:180-212, 299-371) and the
retention schedules.

Which tokens: per keyframe the R register tokens are always kept; of its h*w patch tokens
k(n) are kept, chosen on the backend *input* features of that frame (the block -2 half of its
frontend map tokens): distance = 1 - cosine similarity (norms clamped at 1e-6); the first token
is the one whose nearest other token is farthest; then greedily the token whose minimum
distance to the chosen set is largest (greedy max-min). One index set serves K and V of every
global block. Queries are never pruned: the pruned K/V are used inside the backend pass itself
and then become the frontend's cache.

Greedy max-min is prefix-consistent (the first k picks do not depend on how many are asked
for), so each keyframe's full greedy *order* is computed once and any k is its first k entries,
sorted. Frontend map tokens never change, so the order never goes stale.

Schedules, with n = number of keyframes in the backend pass, hw = patch tokens per frame,
n0 = `pool_frames`, gamma = `gamma` (ratio r(n) of patch tokens kept per frame):

    none:      no pruning                      cached patch tokens  n * hw
    constant:  r(n) = gamma                    ~ gamma * n * hw            O(n)
    sqrt:      r(n) = min(1, sqrt(n0 / n))     ~ hw * sqrt(n0 * n)         O(sqrt n)
    log:       r(n) = min(1, n0 * (1 + ln(n / n0)) / n)
                                               ~ hw * n0 * (1 + ln(n/n0))  O(log n)

    kept patch tokens per frame k(n) = max(1, round(r(n) * hw));
    cached tokens after the backend = n * (R + k(n)).

The sqrt and log pools are the paper's "sqrt-size" and "log-size KV pool" (Sec. 4.5): with all
queries kept a backend pass costs n * pool, i.e. O(n^1.5) and O(n log n) as the paper states;
the constants are not published, so both start pruning only beyond n0 keyframes (continuous
at n0). Registers are always kept, so the cache strictly grows as n * (R + 1) at least.
Imports only torch.
"""
from __future__ import annotations

import math

import torch


def retention_ratio(schedule: str, num_frames: int, gamma: float = 0.5, pool_frames: int = 10) -> float:
    """r(n) of the module docstring."""
    n = int(num_frames)
    if n < 1:
        raise ValueError(f"retention ratio needs >= 1 keyframe, got {n}")
    if schedule == "none":
        return 1.0
    if schedule == "constant":
        return float(gamma)
    if schedule == "sqrt":
        return min(1.0, math.sqrt(pool_frames / n))
    if schedule == "log":
        return min(1.0, pool_frames * (1.0 + math.log(n / pool_frames)) / n) if n > pool_frames else 1.0
    raise ValueError(f"unknown pruning schedule {schedule!r}")


def kept_patch_tokens(ratio: float, num_patches: int) -> int:
    """k = max(1, round(r * hw)) (sf.py:332-358)."""
    return max(1, min(num_patches, int(round(ratio * num_patches))))


def cosine_distance(features: torch.Tensor) -> torch.Tensor:
    """(P, C) -> (P, P) 1 - cosine similarity, norms clamped at 1e-6, in float32."""
    f = features.float()
    f = f / f.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    return 1.0 - f @ f.T


def greedy_maxmin_order(features: torch.Tensor, count: int | None = None) -> torch.Tensor:
    """DivPrune's greedy order of the P tokens in `features` (P, C): the first `count` (default
    all) picks, in pick order. Ties break towards the lower index (argmax's first hit)."""
    P = features.shape[0]
    count = P if count is None else min(int(count), P)
    if count < 1:
        raise ValueError(f"need at least one token to keep, got {count}")
    dist = cosine_distance(features)
    if P == 1:
        return torch.zeros(1, dtype=torch.long, device=features.device)
    # Nearest *other* token of each: the second-smallest entry of its column (the smallest is itself).
    nearest_other = dist.topk(2, dim=0, largest=False).values[1]
    first = int(nearest_other.argmax())
    order = torch.empty(count, dtype=torch.long, device=features.device)
    order[0] = first
    min_dist = dist[first].clone()
    chosen = torch.zeros(P, dtype=torch.bool, device=features.device)
    chosen[first] = True
    for i in range(1, count):
        masked = min_dist.masked_fill(chosen, -math.inf)
        nxt = int(masked.argmax())
        order[i] = nxt
        chosen[nxt] = True
        min_dist = torch.minimum(min_dist, dist[nxt])
    return order


def select_from_order(order: torch.Tensor, k: int) -> torch.Tensor:
    """The k tokens greedy max-min keeps, sorted (the published index order)."""
    return order[:k].sort().values


def backend_keep_index(orders: list[torch.Tensor], k: int, num_registers: int, tokens_per_frame: int) -> torch.Tensor:
    """Flat, frame-major positions to keep in a backend pass over len(orders) keyframes of
    `tokens_per_frame` tokens each: per frame its registers and its k patch tokens
    (`orders[i]` is frame i's greedy order over its patch tokens)."""
    device = orders[0].device
    registers = torch.arange(num_registers, device=device)
    parts = []
    for i, order in enumerate(orders):
        patches = num_registers + select_from_order(order, k)
        parts.append(i * tokens_per_frame + torch.cat([registers, patches]))
    return torch.cat(parts)
