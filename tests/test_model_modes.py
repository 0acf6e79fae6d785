"""The three attention modes: mask semantics from the definitions, fast executors (frame-block
SDPA, FlexAttention) against the dense-mask reference, output contracts, and what each mode
may and may not depend on."""

import pytest
import torch

from _model_helpers import IMAGE_SIZE, active_tiny, assert_outputs_close, images
from slamformer.masks import FrameMask, allowed, key_ranges
from slamformer.model import full_mode_input

pytestmark = pytest.mark.filterwarnings("ignore:flex_attention called without torch.compile")


def expected_visible(mode, N):
    """Key frames each query frame may see, written out from the definitions."""
    m = N // 2
    rows = []
    for q in range(N):
        if mode == "full":
            rows.append(set(range(N)))
        elif mode == "causal":
            rows.append(set(range(max(q, 1) + 1)) & set(range(N)))
        else:
            rows.append(set(range(m)) if q < m else set(range(q + 1)))
    return rows


@pytest.mark.parametrize("mode", ["causal", "mixed", "full"])
@pytest.mark.parametrize("N", [1, 2, 3, 4, 7, 12])
def test_mask_predicate_and_frame_blocks_match_the_definition(mode, N):
    f = torch.arange(N)
    table = allowed(mode, f[:, None], f[None, :], N // 2) if mode != "full" else torch.ones(N, N, dtype=bool)
    assert [set(torch.nonzero(r).flatten().tolist()) for r in table] == expected_visible(mode, N)
    # The frame-block decomposition covers every query frame once with exactly its keys.
    covered = torch.zeros(N, N, dtype=torch.int64)
    for q_lo, q_hi, k_lo, k_hi in key_ranges(mode, N, N // 2):
        covered[q_lo:q_hi, k_lo:k_hi] += 1
    assert torch.equal(covered, table.long())
    # Token-level dense mask is the frame table blown up by P.
    P = 3
    dense = FrameMask(mode, N, P, N // 2, "dense").dense()
    assert torch.equal(dense, table.repeat_interleave(P, 0).repeat_interleave(P, 1))


def test_mask_examples():
    assert allowed("causal", torch.tensor(0), torch.tensor(1), 0)  # init pair sees each other
    assert not allowed("causal", torch.tensor(1), torch.tensor(2), 0)
    assert allowed("mixed", torch.tensor(4), torch.tensor(1), 3)
    assert not allowed("mixed", torch.tensor(1), torch.tensor(3), 3)  # map tokens never see images
    assert not allowed("mixed", torch.tensor(3), torch.tensor(4), 3)  # images causal among themselves
    with pytest.raises(ValueError):
        FrameMask("sideways", 2, 3)


@pytest.fixture(scope="module")
def model():
    return active_tiny()


@pytest.mark.parametrize("N", [2, 5, 9])
@pytest.mark.parametrize("mode", ["causal", "mixed", "full"])
@pytest.mark.parametrize("impl", ["blocks", "flex"])
def test_fast_paths_equal_dense_reference(model, N, mode, impl):
    x = images(N, seed=N)
    with torch.no_grad():
        T = model(x, mode="causal", attn_impl="dense")["map_tokens"]
        ref = model(x, mode=mode, map_tokens=T, image_size=IMAGE_SIZE, attn_impl="dense")
        got = model(x, mode=mode, map_tokens=T, image_size=IMAGE_SIZE, attn_impl=impl)
    assert_outputs_close(got, ref)


def test_modes_really_differ(model):
    """Guard for the equivalence tests: with these weights the masks change the outputs by far
    more than the 1e-5 tolerance."""
    x = images(6)
    with torch.no_grad():
        causal = model(x, mode="causal")
        full = model(mode="full", map_tokens=causal["map_tokens"], image_size=IMAGE_SIZE)
        T = causal["map_tokens"]
        causal_from_T = model(x, mode="mixed", map_tokens=T)
    assert (causal["map_tokens"] - full["map_tokens"]).abs().max() > 1e-2
    assert (causal["camera_poses"] - causal_from_T["camera_poses"]).abs().max() > 1e-3


def test_output_contract(model):
    B, N = 2, 4
    x = images(N, batch=B)
    with torch.no_grad():
        out = model(x, mode="causal")
    H, W = IMAGE_SIZE
    P, C2 = model.tokens_per_frame(IMAGE_SIZE), 2 * model.config.dim
    assert out["local_points"].shape == (B, N, H, W, 3)
    assert out["conf"].shape == (B, N, H, W)
    assert out["camera_poses"].shape == (B, N, 4, 4)
    assert out["points"].shape == (B, N, H, W, 3)
    assert out["map_tokens"].shape == (B, N, P, C2)
    assert (out["local_points"][..., 2] > 0).all()  # z = exp(z_raw)
    T = out["camera_poses"].double()
    R = T[..., :3, :3]
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(B, N, dtype=torch.float64), atol=1e-5, rtol=0)
    assert torch.equal(T[..., 3, :], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(B, N, 4))
    # world points = cam2world applied to local points (independent homogeneous computation)
    local_h = torch.cat([out["local_points"], torch.ones(B, N, H, W, 1)], -1).double()
    world = torch.einsum("bnij,bnhwj->bnhwi", T, local_h)[..., :3]
    torch.testing.assert_close(out["points"].double(), world, atol=1e-5, rtol=1e-5)


def test_batch_elements_are_independent(model):
    x = images(3, batch=2)
    with torch.no_grad():
        both = model(x, mode="causal")
        one = model(x[1:], mode="causal")
    assert_outputs_close({k: v[1:] for k, v in both.items()}, one)


def test_causal_outputs_ignore_the_future(model):
    x = images(5)
    y = x.clone()
    y[:, 3:] = torch.rand_like(y[:, 3:])  # change frames 3 and 4
    with torch.no_grad():
        a, b = model(x, mode="causal"), model(y, mode="causal")
    assert_outputs_close({k: v[:, :3] for k, v in a.items()}, {k: v[:, :3] for k, v in b.items()})
    assert (a["map_tokens"][:, 3] - b["map_tokens"][:, 3]).abs().max() > 1e-3
    # frame 0 sees frame 1 (the initialisation pair)
    z = x.clone()
    z[:, 1] = torch.rand_like(z[:, 1])
    with torch.no_grad():
        c = model(z, mode="causal")
    assert (a["map_tokens"][:, 0] - c["map_tokens"][:, 0]).abs().max() > 1e-3


# The split m is written out, not computed as N // 2, so that an off-by-one in the model's split
# (e.g. (N + 1) // 2) fails here: odd N is where N // 2 and (N + 1) // 2 differ.
@pytest.mark.parametrize("N, m", [(6, 3), (5, 2), (7, 3)])
def test_mixed_uses_only_first_half_of_map_tokens_and_second_half_of_images(model, N, m):
    x = images(N)
    with torch.no_grad():
        T = model(x, mode="causal")["map_tokens"]
        ref = model(x, mode="mixed", map_tokens=T)
        T2 = T.clone()
        T2[:, m:] = torch.randn_like(T2[:, m:])
        T2[..., model.config.dim:] = 0  # the block -1 half is never read
        x2 = x.clone()
        x2[:, :m] = torch.rand_like(x2[:, :m])
        got = model(x2, mode="mixed", map_tokens=T2)
        short = model(x, mode="mixed", map_tokens=T[:, :m])  # only frames [0, N//2) needed
    assert_outputs_close(got, ref)
    assert_outputs_close(short, ref)
    # the map-token half is not influenced by the images half
    x3 = x.clone()
    x3[:, m:] = torch.rand_like(x3[:, m:])
    with torch.no_grad():
        other = model(x3, mode="mixed", map_tokens=T)
    assert_outputs_close({k: v[:, :m] for k, v in other.items()}, {k: v[:, :m] for k, v in ref.items()})


@pytest.mark.parametrize("N, m", [(4, 2), (5, 2), (7, 3)])
def test_full_mode_input_splits_at_the_mixed_split(N, m):
    """Mode 3's input is mode 1's map tokens for the frames mode 2 took as map tokens, [0, m),
    and mode 2's for the rest (m written out, see above)."""
    causal, mixed = torch.zeros(1, N, 2, 4), torch.ones(1, N, 2, 4)
    from_mixed = full_mode_input(causal, mixed)[0, :, 0, 0]
    assert from_mixed.tolist() == [0.0] * m + [1.0] * (N - m)


def test_full_mode_needs_no_images_and_is_frame_permutation_equivariant(model):
    x = images(4)
    with torch.no_grad():
        T = model(x, mode="causal")["map_tokens"]
        out = model(mode="full", map_tokens=T, image_size=IMAGE_SIZE)
        perm = torch.tensor([2, 0, 3, 1])
        out_p = model(mode="full", map_tokens=T[:, perm], image_size=IMAGE_SIZE)
    assert_outputs_close({k: v[:, perm] for k, v in out.items()}, out_p)


def test_training_chain_runs_backward(model):
    """Mode 1 -> mode 2 (first half from mode 1) -> mode 3 on [mode-1 first half | mode-2
    second half], as the published training does; gradients reach the decoder."""
    torch.manual_seed(0)
    m = active_tiny()
    m.train()
    x = images(4)
    out1 = m(x, mode="causal")
    out2 = m(x, mode="mixed", map_tokens=out1["map_tokens"])
    T3 = full_mode_input(out1["map_tokens"], out2["map_tokens"])
    assert torch.equal(T3[:, :2], out1["map_tokens"][:, :2]) and torch.equal(T3[:, 2:], out2["map_tokens"][:, 2:])
    out3 = m(mode="full", map_tokens=T3, image_size=IMAGE_SIZE)
    loss = sum(o["points"].abs().mean() + o["camera_poses"].abs().mean() for o in (out1, out2, out3))
    loss.backward()
    g = m.decoder[1].attn.qkv.weight.grad
    assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0


def test_bad_inputs_are_clear_errors(model):
    x = images(2)
    with pytest.raises(ValueError, match="multiples of the patch size"):
        model(torch.rand(1, 2, 3, 30, 42))
    with pytest.raises(ValueError, match="unknown mode"):
        model(x, mode="bidirectional")
    with pytest.raises(ValueError, match="needs map_tokens"):
        model(x, mode="mixed")
    with pytest.raises(ValueError, match="image_size"):
        model(mode="full", map_tokens=torch.zeros(1, 2, 11, 128))
    with pytest.raises(ValueError, match="map_tokens must be"):
        model(mode="full", map_tokens=torch.zeros(1, 2, 12, 128), image_size=IMAGE_SIZE)
