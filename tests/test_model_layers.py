"""Layer-level properties checked against independent computation: RoPE, the SVD rotation,
the pixel-shuffle layout of the linear heads, the view-plane UV grid, pos-embed resizing."""
import numpy as np
import pytest
import scipy.linalg
import torch

from slamformer.encoder import DinoVisionTransformer
from slamformer.heads import LinearPts3d, svd_orthogonalize, view_plane_uv
from slamformer.layers import RotaryEmbedding2D, patch_positions


def rope_reference(x: np.ndarray, y: int, xpos: int, base: float) -> np.ndarray:
    """Rotate one head vector with explicit 2x2 rotations: channel i pairs with i + d/4 inside
    each half; the first half turns by y * f_j, the second by x * f_j, f_j = base^(-2j/(d/2))."""
    D = x.shape[0]
    q = D // 4
    out = x.copy()
    for half, p in ((0, y), (1, xpos)):
        for j in range(q):
            f = base ** (-(2 * j) / (D // 2))
            a, b = half * D // 2 + j, half * D // 2 + j + q
            c, s = np.cos(p * f), np.sin(p * f)
            out[a] = x[a] * c - x[b] * s
            out[b] = x[b] * c + x[a] * s
    return out


def test_rope_matches_explicit_rotations():
    D, base = 16, 100.0
    rope = RotaryEmbedding2D(D, base)
    pos = patch_positions(2, 3, num_special=2)
    assert pos.tolist()[:3] == [[0, 0], [0, 0], [1, 1]] and pos.tolist()[-1] == [2, 3]
    cos, sin = rope.tables(pos)
    x = torch.randn(1, 2, 2 * len(pos), D, dtype=torch.float64)  # two frames
    got = RotaryEmbedding2D.rotate(x.float(), cos, sin).double()
    for t in range(x.shape[2]):
        y, xp = pos[t % len(pos)].tolist()
        for h in range(2):
            ref = rope_reference(x[0, h, t].numpy(), y, xp, base)
            np.testing.assert_allclose(got[0, h, t].numpy(), ref, atol=1e-5)
    # Special tokens at (0, 0) are not rotated.
    torch.testing.assert_close(got[:, :, :2].float(), x[:, :, :2].float())


def test_rope_scores_depend_only_on_relative_position():
    rope = RotaryEmbedding2D(32, 100.0)
    q, k = torch.randn(32), torch.randn(32)
    def score(pq, pk):
        cq, sq = rope.tables(torch.tensor([pq]))
        ck, sk = rope.tables(torch.tensor([pk]))
        rq = RotaryEmbedding2D.rotate(q.view(1, 1, 1, 32), cq, sq)
        rk = RotaryEmbedding2D.rotate(k.view(1, 1, 1, 32), ck, sk)
        return (rq * rk).sum().item()
    assert score([3, 5], [1, 2]) == pytest.approx(score([7, 9], [5, 6]), abs=1e-4)
    assert score([3, 5], [1, 2]) != pytest.approx(score([3, 5], [2, 1]), abs=1e-3)


def test_rope_is_float32_under_bf16_input():
    rope = RotaryEmbedding2D(16)
    cos, sin = rope.tables(patch_positions(2, 2, 1))
    x = torch.randn(1, 1, 5, 16).bfloat16()
    out = RotaryEmbedding2D.rotate(x, cos, sin)
    assert out.dtype == torch.bfloat16
    ref = RotaryEmbedding2D.rotate(x.float(), cos, sin)
    torch.testing.assert_close(out.float(), ref, atol=1e-2, rtol=1e-2)


def test_svd_orthogonalize_is_nearest_rotation_of_row_normalised_matrix():
    torch.manual_seed(0)
    m = torch.randn(64, 9, dtype=torch.float64)
    R = svd_orthogonalize(m)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(64, dtype=torch.float64))
    for i in range(64):
        M = m[i].view(3, 3).numpy()
        M = M / np.linalg.norm(M, axis=1, keepdims=True)
        U, _ = scipy.linalg.polar(M)  # nearest orthogonal matrix
        if np.linalg.det(U) > 0:
            np.testing.assert_allclose(R[i].numpy(), U, atol=1e-10)
        else:  # reflection: the det fix flips the weakest singular direction
            u, s, vt = np.linalg.svd(M)
            np.testing.assert_allclose(R[i].numpy(), u @ np.diag([1, 1, -1]) @ vt, atol=1e-10)


def _procrustes_by_autograd(m):
    """The published special orthogonalisation, differentiated by torch through the SVD."""
    u, _, vh = torch.linalg.svd(m)
    det = torch.linalg.det(u @ vh)
    return torch.cat([u[..., :2], u[..., 2:] * det[..., None, None]], dim=-1) @ vh


def test_special_procrustes_gradient_equals_finite_differences_and_svd_autograd():
    """The hand-written backward (both the usual case and a fixed reflection) against central
    finite differences, and against torch's SVD backward where that one is well-conditioned."""
    from slamformer.heads import SpecialProcrustes

    torch.manual_seed(0)
    m = torch.randn(40, 3, 3, dtype=torch.float64, requires_grad=True)
    assert 5 < int((torch.linalg.det(m) < 0).sum()) < 35      # both branches exercised
    assert torch.autograd.gradcheck(SpecialProcrustes.apply, (m[:12].detach().clone().requires_grad_(),))
    g = torch.randn(40, 3, 3, dtype=torch.float64)
    ours, = torch.autograd.grad((SpecialProcrustes.apply(m) * g).sum(), m)
    ref, = torch.autograd.grad((_procrustes_by_autograd(m) * g).sum(), m)
    torch.testing.assert_close(ours, ref, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(SpecialProcrustes.apply(m), _procrustes_by_autograd(m), rtol=0, atol=0)


def test_special_procrustes_gradient_is_finite_at_a_rotation():
    """At an exact rotation (repeated singular values, where a trained camera head ends up)
    torch's SVD backward is NaN in float32; ours equals the analytic value there: for
    M = R, dR = R skew(R^T dM) / 1 (s_i + s_j = 2), so the gradient is R skew(R^T G) where
    skew(A) = (A - A^T) / 2."""
    from slamformer.heads import SpecialProcrustes

    torch.manual_seed(1)
    R = _procrustes_by_autograd(torch.randn(6, 3, 3, dtype=torch.float64)).float()
    G = torch.randn(6, 3, 3)
    m = R.clone().requires_grad_()
    ours, = torch.autograd.grad((SpecialProcrustes.apply(m) * G).sum(), m)
    A = R.transpose(-1, -2) @ G
    torch.testing.assert_close(ours, R @ (A - A.transpose(-1, -2)) / 2, rtol=1e-4, atol=1e-5)
    m2 = R.clone().requires_grad_()
    theirs, = torch.autograd.grad((_procrustes_by_autograd(m2) * G).sum(), m2)
    assert not torch.isfinite(theirs).all()   # what the published head's backward gave


def test_linear_head_pixel_shuffle_layout():
    """Token (i, j)'s output value c*p*p + a*p + b lands at pixel (i*p + a, j*p + b), channel c."""
    p, C, gh, gw = 3, 2, 2, 4
    head = LinearPts3d(p, dim=1, out_channels=C)
    with torch.no_grad():
        head.proj.weight.fill_(1000.0)  # feature = token index, scaled into the thousands
        head.proj.bias.copy_(torch.arange(C * p * p, dtype=torch.float32))
        out = head(torch.arange(gh * gw, dtype=torch.float32).view(1, gh * gw, 1), gh, gw)[0]
    for c in range(C):
        for i in range(gh):
            for j in range(gw):
                for a in range(p):
                    for b in range(p):
                        expect = 1000 * (i * gw + j) + c * p * p + a * p + b
                        assert out[c, i * p + a, j * p + b].item() == expect


def test_view_plane_uv_grid():
    uv = view_plane_uv(4, 2, 2.0, torch.float64, None)
    assert uv.shape == (2, 2, 4)
    span_x, span_y = 2 / 5 ** 0.5, 1 / 5 ** 0.5
    # Pixel centres: u at (i + 0.5) / W * 2 - 1 times span_x.
    expect_u = [((i + 0.5) / 4 * 2 - 1) * span_x for i in range(4)]
    expect_v = [((i + 0.5) / 2 * 2 - 1) * span_y for i in range(2)]
    torch.testing.assert_close(uv[0, 0], torch.tensor(expect_u, dtype=torch.float64))
    torch.testing.assert_close(uv[1, :, 0], torch.tensor(expect_v, dtype=torch.float64))


def test_pos_embed_table_used_unchanged_on_its_own_grid_and_resized_otherwise():
    enc = DinoVisionTransformer(patch_size=14, dim=16, depth=1, num_heads=2, num_register_tokens=2, pos_grid=4)
    same = enc.position_embedding(4, 4, torch.float32)
    assert torch.equal(same, enc.pos_embed)
    with torch.no_grad():
        enc.pos_embed[:, 1:] = 0.7  # a constant table resizes to the same constant
    other = enc.position_embedding(3, 5, torch.float32)
    assert other.shape == (1, 1 + 15, 16)
    torch.testing.assert_close(other[:, 1:], torch.full((1, 15, 16), 0.7))
    torch.testing.assert_close(other[:, 0], enc.pos_embed[:, 0])
    tokens = enc(torch.rand(2, 3, 42, 70))
    assert tokens.shape == (2, 15, 16)
