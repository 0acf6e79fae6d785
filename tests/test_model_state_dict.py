"""The `large` network has exactly the published state-dict keys, shapes and order (both head
variants), built on the meta device so nothing is allocated."""
from pathlib import Path

import pytest
import torch

from slamformer.model import SIZES, SLAMFormer, SLAMFormerConfig

# Copies of /work/shared/reference/*_state_dict.txt (read off the published model definition).
REFERENCE = Path(__file__).parent / "fixtures" / "model_keys"
VARIANTS = [(False, "slamformer_v1_state_dict.txt"), (True, "slamformer_v1.1_convhead_state_dict.txt")]


def read_key_list(path: Path) -> list[tuple[str, tuple[int, ...]]]:
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            key, shape = line.split()
            rows.append((key, tuple(int(d) for d in shape.split("x"))))
    return rows


@pytest.mark.parametrize("conv, filename", VARIANTS)
def test_large_matches_published_key_list(conv, filename):
    path = REFERENCE / filename
    if not path.is_file():
        pytest.skip(f"reference key list {path} not present")
    with torch.device("meta"):
        model = SLAMFormer(SLAMFormerConfig.named("large", conv_point_head=conv))
    assert all(t.is_meta for t in model.state_dict().values())  # nothing allocated
    got = [(k, tuple(v.shape)) for k, v in model.state_dict().items()]
    expected = read_key_list(path)
    assert [k for k, _ in got] == [k for k, _ in expected]
    assert got == expected


def test_large_architecture_facts():
    with torch.device("meta"):
        model = SLAMFormer("large")
    c = model.config
    assert (c.depth, c.dim, c.heads, c.num_register_tokens, c.rope_base) == (36, 1024, 16, 5, 100.0)
    assert model.decoder[0].ls1.init_values == 0.01
    assert model.decoder[0].attn.q_norm.eps == 1e-5 and model.decoder[0].norm1.eps == 1e-6
    assert len(model.encoder.blocks) == 24 and model.encoder.register_tokens.shape[1] == 4
    assert not hasattr(model.encoder, "mask_token")
    assert 958e6 < sum(p.numel() for p in model.parameters()) < 960e6


@pytest.mark.parametrize("size", [s for s in SIZES if s != "large"])
def test_small_sizes_share_the_layout(size):
    """Small sizes are the same code: same key names up to block counts."""
    with torch.device("meta"):
        small = SLAMFormer(size)
        large = SLAMFormer("large")

    def pattern(model):
        import re
        return {re.sub(r"\.\d+\.", ".#.", k) for k in model.state_dict()}

    assert pattern(small) == pattern(large)


def test_unknown_size_is_rejected():
    with pytest.raises(ValueError, match="unknown SLAMFormer size"):
        SLAMFormerConfig.named("huge")


@pytest.mark.slow
def test_large_forward_shapes_on_meta_device():
    """The large network's three modes wired end to end at 518x392 (shapes only, no memory)."""
    with torch.device("meta"):
        model = SLAMFormer("large")
        x = torch.rand(1, 2, 3, 392, 518)
        out1 = model(x, mode="causal", attn_impl="blocks")
        out2 = model(x, mode="mixed", map_tokens=out1["map_tokens"], attn_impl="blocks")
        out3 = model(mode="full", map_tokens=out2["map_tokens"], image_size=(392, 518))
    P = 5 + 28 * 37
    for out in (out1, out2, out3):
        assert out["map_tokens"].shape == (1, 2, P, 2048)
        assert out["local_points"].shape == (1, 2, 392, 518, 3) and out["conf"].shape == (1, 2, 392, 518)
        assert out["camera_poses"].shape == (1, 2, 4, 4) and out["points"].shape == (1, 2, 392, 518, 3)
