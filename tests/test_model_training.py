"""Training affordances: bf16 autocast, gradient checkpointing (same gradients), freezing
helpers, and a graph-break-free torch.compile trace of the hot path."""
import pytest
import torch

from _model_helpers import IMAGE_SIZE, active_tiny, images


def three_mode_loss(model, x):
    from slamformer.model import full_mode_input
    out1 = model(x, mode="causal")
    out2 = model(x, mode="mixed", map_tokens=out1["map_tokens"])
    out3 = model(mode="full", map_tokens=full_mode_input(out1["map_tokens"], out2["map_tokens"]),
                 image_size=IMAGE_SIZE)
    return sum(o["local_points"].abs().mean() + o["conf"].mean() + o["camera_poses"].abs().mean()
               for o in (out1, out2, out3))


def test_bf16_autocast_forward_backward():
    model = active_tiny(conv_point_head=True).train()
    x = images(4)
    with torch.no_grad():
        ref = model(x, mode="causal")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(x, mode="causal")
        loss = three_mode_loss(model, x)
    loss.backward()
    # Heads' geometry stays float32 under autocast.
    for k in ("local_points", "conf", "camera_poses", "points"):
        assert out[k].dtype == torch.float32 and torch.isfinite(out[k]).all(), k
    R = out["camera_poses"][..., :3, :3].double()
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R),
                               atol=1e-5, rtol=0)
    rel = (out["map_tokens"].float() - ref["map_tokens"]).norm() / ref["map_tokens"].norm()
    assert rel < 0.05
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


@pytest.mark.parametrize("conv", [False, True])
def test_gradient_checkpointing_gives_the_same_gradients(conv):
    x = images(4)
    grads = []
    for ckpt in (False, True):
        model = active_tiny(seed=5, conv_point_head=conv).train()
        model.set_grad_checkpointing(decoder=ckpt, heads=ckpt, encoder=ckpt)
        three_mode_loss(model, x).backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 100
    for n in grads[0]:
        torch.testing.assert_close(grads[1][n], grads[0][n], atol=1e-5, rtol=1e-4, msg=n)


def test_freeze_helpers():
    model = active_tiny().train()
    frozen = model.freeze(encoder=True, register_token=True, camera=False)
    assert "register_token" in frozen and any(n.startswith("encoder.") for n in frozen)
    assert not any(n.startswith("camera_") for n in frozen)
    three_mode_loss(model, images(4)).backward()
    assert all(p.grad is None for n, p in model.named_parameters() if n in frozen)
    assert model.camera_head.fc_rot.weight.grad is not None
    assert model.decoder[0].attn.qkv.weight.grad is not None

    paper = active_tiny()
    frozen = paper.freeze(camera=True)  # the paper's setting: camera decoder + head frozen too
    assert any(n.startswith("camera_decoder.") for n in frozen) and "camera_head.fc_t.weight" in frozen
    assert not paper.camera_head.fc_t.weight.requires_grad
    assert paper.point_head.proj.weight.requires_grad


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["causal", "mixed"])
def test_torch_compile_traces_without_graph_breaks(mode):
    """fullgraph=True fails on any graph break (e.g. data-dependent Python branching)."""
    model = active_tiny()
    x = images(4)
    with torch.no_grad():
        ref = model(x, mode="causal")
        T = ref["map_tokens"]
        ref = model(x, mode=mode, map_tokens=T)
        compiled = torch.compile(model, backend="eager", fullgraph=True)
        out = compiled(x, mode=mode, map_tokens=T)
    for k in ref:
        torch.testing.assert_close(out[k], ref[k], atol=1e-5, rtol=1e-5)
