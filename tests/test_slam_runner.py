"""The SLAM runner against the batched passes (fp32, 1e-5), with every frame a keyframe:
frontend steps = `causal`; the final backend = `full` on the frontend map tokens; a frontend
step after a backend = the second half of `mixed`; and the final output after a mid-run
backend = `full` on the published three-mode composition of causal and mixed map tokens."""
import numpy as np
import pytest
import torch

from _model_helpers import IMAGE_SIZE, active_tiny, images
from slamformer.model import full_mode_input
from slamformer.slam import SLAM, SLAMConfig
from slamformer.slam.images import preprocess
from slamformer.slam import passes

KEYS = ("camera_poses", "points", "local_points", "conf")


@pytest.fixture(scope="module")
def model():
    return active_tiny(seed=5)


def as_uint8(x: torch.Tensor) -> list[np.ndarray]:
    """(1, N, 3, H, W) in [0,1] -> N RGB uint8 frames that preprocess back exactly."""
    return [(f.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for f in x[0]]


def quantised(n, seed):
    frames = as_uint8(images(n, seed=seed))
    return frames, torch.stack([preprocess(f, IMAGE_SIZE[1], 14) for f in frames])[None]


def config(every=100, schedule="none", **pruning):
    cfg = SLAMConfig(image_width=IMAGE_SIZE[1])
    cfg.keyframe.mode = "all"
    cfg.backend.every = every
    cfg.pruning.schedule = schedule
    for k, v in pruning.items():
        setattr(cfg.pruning, k, v)
    cfg.output.frontend_outputs = True
    return cfg


def run(model, frames, cfg):
    slam = SLAM(model, cfg)
    for i, f in enumerate(frames):
        slam.add_frame(f, float(i))
    return slam, slam.finish()


def result_outputs(res):
    return {"camera_poses": res.cam2world, "points": res.points, "local_points": res.local_points, "conf": res.conf}


def frontend_outputs(res):
    fe = res.frontend
    return {"camera_poses": fe["cam2world"], "points": fe["points"], "local_points": fe["local_points"], "conf": fe["conf"]}


def assert_close(got: dict, ref: dict, frames=slice(None)):
    for k in KEYS:
        r = ref[k][0, frames].double().numpy()
        np.testing.assert_allclose(np.asarray(got[k], dtype=np.float64), r, atol=1e-5, rtol=1e-5, err_msg=k)


def test_preprocess_keeps_rgb_order_and_size():
    red = np.zeros((30, 40, 3), np.uint8)
    red[..., 0] = 255
    x = preprocess(red, 42, 14)
    assert x.shape == (3, 28, 42)  # 30 * 42 / 40 / 14 = 2.25 -> 2 patches
    assert torch.allclose(x[0], torch.ones(28, 42)) and x[1:].abs().max() == 0
    # portrait: the width is the target, the height is centre-cropped to it (published "crop")
    assert preprocess(np.zeros((200, 50, 3), np.uint8), 42, 14).shape == (3, 42, 42)


@pytest.mark.parametrize("N", [2, 5])
def test_frontend_equals_causal_and_final_equals_full(model, N):
    frames, x = quantised(N, seed=N)
    _, res = run(model, frames, config(every=100))
    with torch.no_grad():
        causal = model(x, mode="causal", attn_impl="dense")
        full = model(mode="full", map_tokens=causal["map_tokens"], image_size=IMAGE_SIZE, attn_impl="dense")
    assert_close(frontend_outputs(res), causal)
    assert_close(result_outputs(res), full)
    assert res.stats["backend_passes"] == 1 and list(res.frame_indices) == list(range(N))


@pytest.mark.parametrize("N", [4, 6])
def test_step_after_backend_equals_mixed(model, N):
    """T = N/2: a backend after keyframe T, then frontend steps on its cache (= mixed, second
    half); the backend after keyframe 2T refines causal (first half) + mixed (second half) map
    tokens. (Odd N cannot match: a backend would also run after keyframe 2T < N.)"""
    m = N // 2
    frames, x = quantised(N, seed=10 + N)
    slam, res = run(model, frames, config(every=m))
    with torch.no_grad():
        causal = model(x, mode="causal", attn_impl="dense")
        mixed = model(x, mode="mixed", map_tokens=causal["map_tokens"], attn_impl="dense")
        full = model(mode="full", map_tokens=full_mode_input(causal["map_tokens"], mixed["map_tokens"]),
                     image_size=IMAGE_SIZE, attn_impl="dense")
    fe = frontend_outputs(res)
    assert_close({k: v[:m] for k, v in fe.items()}, causal, frames=slice(0, m))
    assert_close({k: v[m:] for k, v in fe.items()}, mixed, frames=slice(m, N))
    assert_close(result_outputs(res), full)
    assert slam.backend_keyframes == [m, N]


def test_runs_share_a_model_without_state(model):
    frames, _ = quantised(5, seed=3)
    cfg = config(every=2, schedule="constant", gamma=0.5)
    _, ref = run(model, frames, cfg)
    a, b = SLAM(model, cfg), SLAM(model, cfg)
    other, _ = quantised(5, seed=4)
    for f, g in zip(frames, other):  # interleaved with an unrelated sequence
        a.add_frame(f)
        b.add_frame(g)
    got = a.finish()
    np.testing.assert_array_equal(got.cam2world, ref.cam2world)
    np.testing.assert_array_equal(got.points, ref.points)
    assert not any(isinstance(v, SLAM) for v in vars(model).values())
    model.train()  # a trainer's model in training mode is left in it (validation calls the runner)
    try:
        slam = SLAM(model, cfg)
        slam.add_frame(frames[0])
        slam.add_frame(frames[1])
        slam.finish()
        assert model.training
    finally:
        model.eval()


def test_pruned_backend_equals_masked_full_attention(model):
    """The pruned backend (keys/values index_select'ed in every global block, all queries
    kept) equals the batched decoder with those keys masked out of global attention."""
    frames, x = quantised(4, seed=7)
    with torch.no_grad():
        T = model(x, mode="causal")["map_tokens"]
        P = T.shape[2]
        g = torch.Generator().manual_seed(0)
        keep = torch.sort(torch.randperm(4 * P, generator=g)[: 4 * P // 2]).values
        got, cache = passes.pruned_backend(model, T, IMAGE_SIZE, keep)

        class KeyMask:
            def attend(self, q, k, v):
                allowed = torch.zeros(k.shape[2], dtype=torch.bool)
                allowed[keep] = True
                return torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=allowed[None, None, None, :])

        C = model.config.dim
        ref = model.decoder(T[..., :C], model.rope_tables(IMAGE_SIZE, "cpu"), KeyMask())
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)
    assert cache.num_tokens == len(keep) and cache.frame_tokens == tuple(torch.bincount(keep // P, minlength=4).tolist())


def test_constant_ratio_one_is_a_noop(model):
    frames, _ = quantised(5, seed=8)
    _, ref = run(model, frames, config(every=2))
    slam, got = run(model, frames, config(every=2, schedule="constant", gamma=1.0))
    np.testing.assert_allclose(got.points, ref.points, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(got.cam2world, ref.cam2world, atol=1e-5, rtol=1e-5)
    assert got.stats["cache_tokens"] == ref.stats["cache_tokens"] == 5 * model.tokens_per_frame(IMAGE_SIZE)
    assert all(o is not None for o in slam._orders)  # the pruning path did run


def test_pruning_changes_outputs(model):
    frames, _ = quantised(5, seed=8)
    _, ref = run(model, frames, config(every=2))
    _, got = run(model, frames, config(every=2, schedule="constant", gamma=0.34))
    assert np.abs(got.points - ref.points).max() > 1e-4


def test_per_frame_poses_and_single_keyframe(model):
    """With a threshold no frame passes, the first frame is the only keyframe; the run still
    ends (published defect 8), and per-frame poses cover every frame, keyframe 0 included."""
    frames, _ = quantised(4, seed=9)
    cfg = SLAMConfig(image_width=IMAGE_SIZE[1])
    cfg.keyframe.tau = 1e9
    cfg.output.per_frame_poses = True
    slam = SLAM(model, cfg)
    infos = [slam.add_frame(f, 10.0 + i) for i, f in enumerate(frames)]
    res = slam.finish()
    assert [i.is_keyframe for i in infos] == [True, False, False, False]
    assert res.cam2world.shape == (1, 4, 4) and res.stats["backend_passes"] == 1
    assert list(res.frames["timestamps"]) == [10.0, 11.0, 12.0, 13.0]
    np.testing.assert_allclose(res.frames["cam2world"][0], res.cam2world[0])
    # a non-keyframe before initialisation: the pair pass's relative pose composed with keyframe 0's
    with torch.no_grad():
        pair = torch.stack([preprocess(frames[0], IMAGE_SIZE[1], 14), preprocess(frames[2], IMAGE_SIZE[1], 14)])[None]
        P = passes.pair_camera_poses(model, pair)[0].double()
    expected = res.cam2world[0] @ torch.linalg.solve(P[0], P[1]).numpy()
    np.testing.assert_allclose(res.frames["cam2world"][2], expected, atol=1e-6)


def test_keyframe_rotation_threshold_and_stride(model):
    frames, _ = quantised(6, seed=11)
    cfg = SLAMConfig(image_width=IMAGE_SIZE[1], stride=2)
    cfg.keyframe.tau = 1e9
    slam = SLAM(model, cfg)
    taken = [slam.add_frame(f) for f in frames]
    assert [t is not None for t in taken] == [True, False, True, False, True, False]
    cfg.keyframe.rotation_deg = 1e-6  # any rotation at all
    slam = SLAM(model, cfg)
    kf = [slam.add_frame(f) for f in frames]
    assert all(k.is_keyframe for k in kf if k is not None)


def test_mixed_sizes_and_bad_frames_are_input_errors(model):
    from slamformer.slam import InputError
    slam = SLAM(model, SLAMConfig(image_width=42))
    slam.add_frame(np.zeros((28, 42, 3), np.uint8), name="a.png")
    with pytest.raises(InputError, match="b.png.*differs from the first"):
        slam.add_frame(np.zeros((30, 42, 3), np.uint8), name="b.png")
    with pytest.raises(InputError, match="c.png.*uint8"):
        slam.add_frame(np.zeros((28, 42, 3), np.float32), name="c.png")
    with pytest.raises(InputError, match="no frames"):
        SLAM(model, SLAMConfig(image_width=42)).finish()
