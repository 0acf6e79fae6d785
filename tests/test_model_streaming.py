"""Streaming inference equals the batched passes (fp32, 1e-5): (a) frontend init + steps =
causal; (b) backend then frontend steps on the backend's cache = mixed; (c) backend = full."""
import pytest
import torch

from _model_helpers import IMAGE_SIZE, OUTPUT_KEYS, active_tiny, assert_outputs_close, images
from slamformer.streaming import Backend, Frontend, KVCache


@pytest.fixture(scope="module")
def model():
    return active_tiny(seed=3)


def concat(outs):
    return {k: torch.cat([o[k] for o in outs], dim=1) for k in OUTPUT_KEYS}


def run_frontend(model, x, cache=None, start=0):
    fe = Frontend(model)
    outs = []
    if cache is None:
        out, cache = fe.init(x[:, : min(2, x.shape[1])])
        outs.append(out)
        start = out["map_tokens"].shape[1]
    for i in range(start, x.shape[1]):
        out, cache = fe.step(x[:, i], cache)
        outs.append(out)
    return concat(outs), cache


@pytest.mark.parametrize("N", [1, 2, 3, 5, 12])
def test_frontend_incremental_equals_batched_causal(model, N):
    x = images(N, seed=N, batch=2)
    with torch.no_grad():
        ref = model(x, mode="causal", attn_impl="dense")
        got, cache = run_frontend(model, x)
    assert_outputs_close(got, ref)
    P = model.tokens_per_frame(IMAGE_SIZE)
    assert cache.num_frames == N and cache.frame_tokens == (P,) * N
    assert len(cache.keys) == model.decoder.num_global_blocks
    assert cache.keys[0].shape == (2, model.config.heads, N * P, model.config.dim // model.config.heads)


@pytest.mark.parametrize("N", [2, 5, 8, 12])
def test_backend_cache_then_frontend_equals_batched_mixed(model, N):
    m = N // 2
    x = images(N, seed=10 + N)
    with torch.no_grad():
        T = model(x, mode="causal")["map_tokens"]
        ref = model(x, mode="mixed", map_tokens=T, attn_impl="dense")
        back, cache = Backend(model)(T[:, :m], IMAGE_SIZE)
        front, cache = run_frontend(model, x, cache=cache, start=m)
    got = {k: torch.cat([back[k], front[k]], dim=1) for k in OUTPUT_KEYS}
    assert_outputs_close(got, ref)
    assert cache.num_frames == N


@pytest.mark.parametrize("N", [1, 4, 12])
def test_backend_equals_batched_full(model, N):
    x = images(N, seed=20 + N)
    with torch.no_grad():
        T = model(x, mode="causal")["map_tokens"]
        ref = model(mode="full", map_tokens=T, image_size=IMAGE_SIZE, attn_impl="dense")
        got, cache = Backend(model)(T, IMAGE_SIZE)
    assert_outputs_close(got, ref)
    assert cache.num_frames == N


def test_cache_is_a_value_not_model_state(model):
    x = images(4)
    with torch.no_grad():
        out0, cache0 = Frontend(model).init(x[:, :2])
        out_a, cache_a = Frontend(model).step(x[:, 2], cache0)
        out_b, _ = Frontend(model).step(x[:, 2], cache0)  # same inputs -> same result
    assert cache0.num_frames == 2 and cache_a.num_frames == 3
    assert_outputs_close(out_a, out_b)
    assert not any(isinstance(v, KVCache) for v in vars(model).values())


def test_select_tokens_prunes_keys_only(model):
    """Keeping every token changes nothing; dropping tokens keeps the per-frame bookkeeping
    right (later appends grow it) and does change what the new frame attends to."""
    x = images(3)
    with torch.no_grad():
        _, cache = Frontend(model).init(x[:, :2])
        full_out, _ = Frontend(model).step(x[:, 2], cache)
        keep_all = cache.select_tokens(torch.arange(cache.num_tokens))
        same, _ = Frontend(model).step(x[:, 2], keep_all)
        P = model.tokens_per_frame(IMAGE_SIZE)
        keep = torch.cat([torch.arange(P), torch.arange(P, P + 5)])  # frame 1: registers only
        pruned = cache.select_tokens(keep)
        pruned_out, grown = Frontend(model).step(x[:, 2], pruned)
    assert_outputs_close(same, full_out)
    assert pruned.frame_tokens == (P, 5) and grown.frame_tokens == (P, 5, P)
    assert (pruned_out["map_tokens"] - full_out["map_tokens"]).abs().max() > 1e-4


def test_frontend_rejects_mismatched_inputs(model):
    x = images(3)
    with torch.no_grad():
        _, cache = Frontend(model).init(x[:, :2])
        with pytest.raises(ValueError, match="one keyframe"):
            Frontend(model).step(x[:, 1:], cache)
        with pytest.raises(ValueError, match="differs from the cache"):
            Frontend(model).step(torch.rand(1, 3, 28, 28), cache)
        with pytest.raises(ValueError, match="1 or 2"):
            Frontend(model).init(x)


def test_grown_cache_is_frame_major(model):
    """After init and two steps every cache tensor starts with the earlier cache (new frames
    are appended at the end, never in front), in every global block, keys and values."""
    x = images(4, seed=5)
    fe = Frontend(model)
    with torch.no_grad():
        _, c0 = fe.init(x[:, :2])
        _, c1 = fe.step(x[:, 2], c0)
        _, c2 = fe.step(x[:, 3], c1)
    P = model.tokens_per_frame(IMAGE_SIZE)
    assert (c0.num_tokens, c1.num_tokens, c2.num_tokens) == (2 * P, 3 * P, 4 * P)
    for earlier, later in ((c0, c1), (c1, c2), (c0, c2)):
        L = earlier.num_tokens
        for a, b in zip(earlier.keys + earlier.values, later.keys + later.values):
            assert torch.equal(b[:, :, :L], a)


def test_pruning_a_grown_cache_keeps_the_intended_frames(model):
    """Select per-frame tokens from a cache grown by steps (including one that was pruned
    before growing): what is kept is exactly those frames' K/V, taken from the caches in
    which each frame first appeared."""
    x = images(4, seed=6)
    fe = Frontend(model)
    P = model.tokens_per_frame(IMAGE_SIZE)
    with torch.no_grad():
        _, c0 = fe.init(x[:, :2])
        _, c1 = fe.step(x[:, 2], c0)
        # frame 0: tokens 0..2; frame 1: all; frame 2: last token only
        keep = torch.cat([torch.arange(3), torch.arange(P, 2 * P), torch.tensor([3 * P - 1])])
        pruned = c1.select_tokens(keep)
        _, grown = fe.step(x[:, 3], pruned)
        # prune the grown cache again: frame 1's first 2 kept tokens and frame 3's tokens 1, 4
        offsets = [0, 3, 3 + P, 4 + P]
        keep2 = torch.tensor([offsets[1], offsets[1] + 1, offsets[3] + 1, offsets[3] + 4])
        again = grown.select_tokens(keep2)
    assert pruned.frame_tokens == (3, P, 1) and grown.frame_tokens == (3, P, 1, P)
    assert again.frame_tokens == (0, 2, 0, 2)
    for j in range(len(c1.keys)):
        for kind in ("keys", "values"):
            src0, src1 = getattr(c0, kind)[j], getattr(c1, kind)[j]
            frame3 = getattr(grown, kind)[j][:, :, -P:]
            expect_pruned = torch.cat([src0[:, :, :3], src0[:, :, P:2 * P], src1[:, :, 3 * P - 1:]], dim=2)
            assert torch.equal(getattr(pruned, kind)[j], expect_pruned)
            assert torch.equal(getattr(grown, kind)[j][:, :, :P + 4], expect_pruned)
            expect_again = torch.cat([src0[:, :, P:P + 2], frame3[:, :, [1, 4]]], dim=2)
            assert torch.equal(getattr(again, kind)[j], expect_again)
