"""KV pruning: DivPrune's greedy max-min against a brute-force recomputation, the schedules'
formulas (recomputed here by hand) and the cache sizes the runner ends up with."""
import math

import numpy as np
import pytest
import torch

from _model_helpers import IMAGE_SIZE, active_tiny, images
from slamformer.slam import SLAM, SLAMConfig
from slamformer.slam.pruning import (backend_keep_index, greedy_maxmin_order, kept_patch_tokens,
                                     retention_ratio, select_from_order)


def brute_force_greedy(features: np.ndarray, k: int) -> list[int]:
    """Greedy max-min written out with explicit loops over pairs (float64): start at the token
    whose nearest other token is farthest, then repeatedly add the candidate whose minimum
    distance to the chosen set is largest (lowest index on ties)."""
    P = len(features)
    unit = features / np.maximum(np.linalg.norm(features, axis=1, keepdims=True), 1e-6)
    d = [[1.0 - float(unit[i] @ unit[j]) for j in range(P)] for i in range(P)]
    nearest = [min(d[i][j] for j in range(P) if j != i) for i in range(P)]
    chosen = [max(range(P), key=lambda i: (nearest[i], -i))]
    while len(chosen) < k:
        rest = [c for c in range(P) if c not in chosen]
        chosen.append(max(rest, key=lambda c: (min(d[c][s] for s in chosen), -c)))
    return chosen


@pytest.mark.parametrize("seed,P,C", [(0, 6, 3), (1, 9, 4), (2, 12, 2), (3, 15, 8)])
def test_greedy_equals_brute_force(seed, P, C):
    feats = np.random.default_rng(seed).normal(size=(P, C))
    order = greedy_maxmin_order(torch.tensor(feats, dtype=torch.float64)).tolist()
    assert order == brute_force_greedy(feats, P)
    for k in range(1, P + 1):  # prefix-consistent: asking for k gives the first k
        assert greedy_maxmin_order(torch.tensor(feats), k).tolist() == order[:k]


def test_selection_is_sorted_and_keeps_registers():
    orders = [torch.tensor([4, 0, 2, 1, 3]), torch.tensor([1, 3, 0, 2, 4])]
    R, P = 2, 7
    keep = backend_keep_index(orders, 3, R, P)
    assert keep.tolist() == [0, 1, 2, 4, 6] + [7, 8, 9, 10, 12]
    assert select_from_order(orders[0], 2).tolist() == [0, 4]


def test_retention_formulas():
    n0 = 10
    for n in (1, 5, 10, 11, 25, 100, 400):
        assert retention_ratio("none", n) == 1.0
        assert retention_ratio("constant", n, gamma=0.25) == 0.25
        assert retention_ratio("sqrt", n, pool_frames=n0) == pytest.approx(min(1.0, (n0 / n) ** 0.5))
        expect_log = 1.0 if n <= n0 else n0 * (1 + math.log(n / n0)) / n
        assert retention_ratio("log", n, pool_frames=n0) == pytest.approx(expect_log)
    # pools: sqrt ~ hw*sqrt(n0 n), log ~ hw*n0*(1 + ln(n/n0)); sublinear, log below sqrt
    pool = {s: [retention_ratio(s, n, pool_frames=n0) * n for n in (100, 400)] for s in ("sqrt", "log")}
    assert pool["sqrt"][1] / pool["sqrt"][0] == pytest.approx(2.0)
    assert pool["log"][1] - pool["log"][0] == pytest.approx(n0 * math.log(4))
    assert kept_patch_tokens(0.001, 6) == 1 and kept_patch_tokens(0.5, 6) == 3 and kept_patch_tokens(1.0, 6) == 6


@pytest.mark.parametrize("schedule,gamma", [("constant", 0.5), ("sqrt", 0.5), ("log", 0.5), ("none", 0.5)])
def test_runner_cache_sizes_follow_schedule(schedule, gamma):
    model = active_tiny(seed=2)
    R = model.config.num_register_tokens
    P = model.tokens_per_frame(IMAGE_SIZE)
    hw = P - R
    cfg = SLAMConfig(image_width=IMAGE_SIZE[1])
    cfg.keyframe.mode = "all"
    cfg.backend.every = 2
    cfg.pruning.schedule, cfg.pruning.gamma, cfg.pruning.pool_frames = schedule, gamma, 2
    slam = SLAM(model, cfg)
    x = images(9, seed=4)
    for f in x[0]:
        slam.add_frame((f.permute(1, 2, 0).numpy() * 255).astype(np.uint8))
    slam.finish()
    assert slam.backend_keyframes == [2, 4, 6, 8, 9]

    def expected_k(n):  # hand formulas of the module docstring, n0 = 2
        r = {"none": 1.0, "constant": gamma, "sqrt": min(1.0, math.sqrt(2 / n)),
             "log": 1.0 if n <= 2 else min(1.0, 2 * (1 + math.log(n / 2)) / n)}[schedule]
        return max(1, round(r * hw))

    history = dict()
    for n, tokens in slam.cache_tokens:
        history.setdefault(n, []).append(tokens)
    for n in slam.backend_keyframes:
        # after the backend over n keyframes: n * (R + k(n)) tokens
        assert history[n][-1] == n * (R + expected_k(n)), (n, history[n])
    # a frontend step after a backend appends one whole frame
    assert history[5] == [4 * (R + expected_k(4)) + P]
    assert slam.cache.frame_tokens == (R + expected_k(9),) * 9
