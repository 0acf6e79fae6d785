"""The training losses against independent computations: a loop-by-loop numpy reference of the
published recipe (OFFICIAL_TRAINING.md 2.1-2.5) on small hand-made cases, s* against brute
force, and the invariances the losses must have."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from training.losses import (LossConfig, l1_scale, mode_loss, normalize_targets, point_normals,
                             three_mode_loss)

CFG = LossConfig()


# ---------------------------------------------------------------- fixtures
def random_poses(n, rng, spread=1.0):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    T[:, :3, 3] = rng.normal(scale=spread, size=(n, 3))
    return T


def make_batch(B=2, N=3, H=5, W=6, seed=0, invalid_share=0.2):
    """A GT batch in the loader's layout (float64): depth, K, poses, local/world points, valid."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 4.0, size=(B, N, H, W))
    valid = rng.random((B, N, H, W)) > invalid_share
    depth[~valid] = 0.0
    K = np.array([[5.0, 0, (W - 1) / 2], [0, 5.0, (H - 1) / 2], [0, 0, 1]])
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    local = np.stack([x * depth, y * depth, depth], -1)
    cam2world = np.stack([random_poses(N, rng) for _ in range(B)])
    world = np.einsum("bnij,bnhwj->bnhwi", cam2world[..., :3, :3], local) + cam2world[:, :, None, None, :3, 3]
    world[~valid] = cam2world[:, :, None, None, :3, 3].repeat(H, 2).repeat(W, 3)[~valid]
    t = lambda a: torch.tensor(a, dtype=torch.float64)
    return {"depth": t(depth), "valid": torch.tensor(valid), "K": t(np.broadcast_to(K, (B, N, 3, 3)).copy()),
            "cam2world": t(cam2world), "local_points": t(local), "world_points": t(world)}


def make_pred(batch, seed=1, noise=0.3):
    rng = np.random.default_rng(seed)
    B, N, H, W, _ = batch["local_points"].shape
    local = batch["local_points"].numpy() * 1.7 + rng.normal(scale=noise, size=(B, N, H, W, 3))
    local[..., 2] = np.abs(local[..., 2]) + 0.1
    conf = rng.uniform(0.5, 3.0, size=(B, N, H, W))
    poses = np.stack([random_poses(N, rng, spread=2.0) for _ in range(B)])
    t = lambda a: torch.tensor(a, dtype=torch.float64)
    return {"local_points": t(local), "conf": t(conf), "camera_poses": t(poses)}


# ---------------------------------------------------------------- the numpy reference
def ref_normalise(batch, b):
    """One sequence b: (E' (N,4,4) with t / s_gt, local / s_gt, depth / s_gt, valid, s_gt)."""
    c2w = batch["cam2world"][b].numpy()
    world = batch["world_points"][b].numpy()
    valid = batch["valid"][b].numpy()
    E = np.linalg.inv(c2w)
    E_rel = np.stack([E[i] @ np.linalg.inv(E[0]) for i in range(len(E))])
    total, count = 0.0, 0
    for i in range(world.shape[0]):
        for yy in range(world.shape[1]):
            for xx in range(world.shape[2]):
                if valid[i, yy, xx]:
                    p = E[0, :3, :3] @ world[i, yy, xx] + E[0, :3, 3]
                    total += np.linalg.norm(p)
                    count += 1
    s_gt = min(max(total / (count + 1e-3), 1e-6), 1e6)
    E_rel[:, :3, 3] /= s_gt
    return E_rel, batch["local_points"][b].numpy() / s_gt, batch["depth"][b].numpy() / s_gt, valid, s_gt


def ref_scale(x, y, w):
    """Brute force: the candidate ratio with the smallest sum w |s x - y| (first on ties)."""
    x, y, w = x.ravel(), y.ravel(), w.ravel()
    cands = y[w > 0] / np.where(np.abs(x[w > 0]) < 1e-7, 1e-7, x[w > 0])
    costs = [np.sum(w * np.abs(s * x - y)) for s in cands]
    return cands[int(np.argmin(costs))], min(costs)


def quat(R):
    q = Rotation.from_matrix(R).as_quat()  # x y z w
    return q if q[3] >= 0 else -q


def huber(e, d=0.1):
    a = np.abs(e)
    return np.where(a <= d, 0.5 * e * e / d, a - 0.5 * d)


def ref_normals(P):
    """(4, H, W, 3) unit normals with zero padding, loops over pixels."""
    H, W, _ = P.shape
    pad = np.zeros((H + 2, W + 2, 3))
    pad[1:-1, 1:-1] = P
    out = np.zeros((4, H, W, 3))
    for yy in range(H):
        for xx in range(W):
            c = pad[yy + 1, xx + 1]
            up, left = pad[yy, xx + 1] - c, pad[yy + 1, xx] - c
            down, right = pad[yy + 2, xx + 1] - c, pad[yy + 1, xx + 2] - c
            for k, (a, b) in enumerate([(up, left), (left, down), (down, right), (right, up)]):
                n = np.cross(a, b)
                out[k, yy, xx] = n / max(np.linalg.norm(n), 1e-6)
    return out


def ref_mode_loss(pred, batch, b, conf_activation="clamp", normal_weight=1.0):
    """The published loss of one sequence, written out pixel by pixel (with the from-scratch
    options: sigma = exp(raw conf), the normal term scaled)."""
    E_gt, local_gt, depth_gt, valid, _ = ref_normalise(batch, b)
    N, H, W, _ = local_gt.shape
    lp = pred["local_points"][b].numpy()
    raw = pred["conf"][b].numpy()
    conf = np.exp(np.minimum(raw, 20.0)) if conf_activation == "exp" else np.maximum(raw, 1e-6)
    s, _ = ref_scale(np.where(lp < 0, -lp, lp), np.where(lp < 0, -local_gt, local_gt),
                     np.repeat(valid[..., None], 3, -1).astype(float))
    # camera
    E_pred = np.linalg.inv(pred["camera_poses"][b].numpy())
    lt, lq = [], []
    for i in range(N):
        for j in range(N):
            rp = E_pred[i] @ np.linalg.inv(E_pred[j])
            rg = E_gt[i] @ np.linalg.inv(E_gt[j])
            lt.append(huber(rp[:3, 3] * s - rg[:3, 3]))
            lq.append(huber(quat(rp[:3, :3]) - quat(rg[:3, :3])))
    camera = np.mean(lt) + np.mean(lq)
    # depth and pointmap
    depth_terms, pmap_terms = [], []
    gt_c2c0 = [E_gt[0] @ np.linalg.inv(E_gt[j]) for j in range(N)]
    pr_c2c0 = [E_pred[0] @ np.linalg.inv(E_pred[j]) for j in range(N)]
    for j in range(N):
        m = valid[j] if valid[j].any() else np.ones_like(valid[j])
        z = lp[j, ..., 2] * s
        main = np.sum(conf[j] * np.abs(z - depth_gt[j]) * m) / m.sum()
        reg = -0.1 * np.sum(np.log(conf[j]) * m) / m.sum()
        gx = gy = 0.0
        for yy in range(H - 1):
            for xx in range(W - 1):
                if valid[j, yy, xx] and valid[j, yy, xx + 1]:
                    gx += abs((z[yy, xx + 1] - z[yy, xx]) - (depth_gt[j, yy, xx + 1] - depth_gt[j, yy, xx]))
                if valid[j, yy, xx] and valid[j, yy + 1, xx]:
                    gy += abs((z[yy + 1, xx] - z[yy, xx]) - (depth_gt[j, yy + 1, xx] - depth_gt[j, yy, xx]))
        grad = (gx + gy) / 2 / ((H - 1) * (W - 1))
        depth_terms.append(main + grad + reg)

        P = (lp[j] @ pr_c2c0[j][:3, :3].T + pr_c2c0[j][:3, 3]) * s
        G = local_gt[j] @ gt_c2c0[j][:3, :3].T + gt_c2c0[j][:3, 3]
        main = np.sum(conf[j] * np.abs(P - G).mean(-1) * m) / m.sum()
        normal = np.mean([1 - np.mean(np.sum(ref_normals(P[::st, ::st]) * ref_normals(G[::st, ::st]), -1))
                          for st in (1, 2, 4)])
        pmap_terms.append(main + normal_weight * normal + reg)
    depth, pmap = np.mean(depth_terms), np.mean(pmap_terms)
    return {"camera": camera, "depth": depth, "pointmap": pmap, "scale": s,
            "loss": 2000 * camera + 20 * depth + 10 * pmap}


# ---------------------------------------------------------------- tests
def test_mode_loss_equals_the_loop_reference_term_by_term():
    batch = make_batch(B=2, N=3, H=5, W=6)
    pred = make_pred(batch)
    got = mode_loss(pred, batch, CFG)
    refs = [ref_mode_loss(pred, batch, b) for b in range(2)]
    for key in ("camera", "depth", "pointmap", "loss"):
        assert got[key].dtype == torch.float64
        np.testing.assert_allclose(got[key].item(), np.mean([r[key] for r in refs]), rtol=1e-10, err_msg=key)
    np.testing.assert_allclose(got["scale"].numpy(), [r["scale"] for r in refs], rtol=1e-12)


def test_exp_confidence_and_normal_weight_equal_the_loop_reference():
    """The from-scratch options (conf_activation exp: sigma = exp(c), regulariser -alpha c;
    normal_weight) against the same pixel loops; raw confidences straddle 0, where the published
    clamp and exp differ most."""
    batch = make_batch(B=2, N=3, H=5, W=6, seed=4)
    pred = make_pred(batch, seed=5)
    pred["conf"] = pred["conf"] - 1.8           # about a third of the raw values below 0
    cfg = LossConfig(conf_activation="exp", normal_weight=0.25)
    got = mode_loss(pred, batch, cfg)
    refs = [ref_mode_loss(pred, batch, b, conf_activation="exp", normal_weight=0.25) for b in range(2)]
    for key in ("camera", "depth", "pointmap", "loss"):
        np.testing.assert_allclose(got[key].item(), np.mean([r[key] for r in refs]), rtol=1e-10, err_msg=key)
    published = mode_loss(pred, batch, CFG)
    assert abs(published["depth"].item() - got["depth"].item()) > 1e-3  # the option changes the value


def test_exp_confidence_has_a_gradient_where_the_published_clamp_has_none():
    """The cause of issue 21: a raw confidence below the clamp gets no gradient from the
    published loss, and one just above it a huge one (alpha / sigma); under exp every pixel
    gets a bounded one."""
    batch = make_batch(B=1, N=2, H=4, W=5, seed=6)
    pred = make_pred(batch, seed=7)
    raw = torch.full_like(pred["conf"], -1e-4)
    raw[..., 0, 0] = 2e-4
    grads = {}
    for act in ("clamp", "exp"):
        c = raw.clone().requires_grad_()
        mode_loss({**pred, "conf": c}, batch, LossConfig(conf_activation=act))["loss"].backward()
        grads[act] = c.grad
    g = grads["clamp"]
    assert (g[..., 1:, :] == 0).all()                 # below the clamp: nothing
    assert g[..., 0, 0].abs().min() > 100             # just above it: -alpha/sigma dominates
    e = grads["exp"][batch["valid"]]                  # invalid pixels are out of every term
    assert (e != 0).all() and e.abs().max() < 50


def test_an_all_invalid_view_uses_every_pixel():
    batch = make_batch(B=1, N=2, H=4, W=5, seed=3)
    batch["valid"][0, 1] = False
    batch["depth"][0, 1] = 0.0
    pred = make_pred(batch, seed=4)
    got = mode_loss(pred, batch, CFG)
    ref = ref_mode_loss(pred, batch, 0)
    for key in ("depth", "pointmap", "loss"):
        np.testing.assert_allclose(got[key].item(), ref[key], rtol=1e-10, err_msg=key)


@pytest.mark.parametrize("seed", range(5))
def test_l1_scale_is_the_brute_force_minimiser(seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(3, 40))
    y = 2.5 * x + rng.normal(scale=0.5, size=(3, 40))
    w = (rng.random((3, 40)) > 0.3).astype(float)
    s = l1_scale(torch.tensor(x), torch.tensor(y), torch.tensor(w))
    for b in range(3):
        _, best = ref_scale(x[b], y[b], w[b])
        cost = np.sum(w[b] * np.abs(s[b].item() * x[b] - y[b]))
        assert cost <= best + 1e-12
        # and it is a minimum of the (convex, piecewise linear) cost
        for eps in (1e-4, -1e-4):
            assert np.sum(w[b] * np.abs((s[b].item() + eps) * x[b] - y[b])) >= cost - 1e-12


def test_l1_scale_carries_gradient_to_the_selected_coordinate():
    x = torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=torch.float64, requires_grad=True)
    y = torch.tensor([[2.0, 4.3, 5.7, 8.8]], dtype=torch.float64)  # distinct ratios
    s = l1_scale(x, y, torch.ones_like(y))
    s.sum().backward()
    k = int(torch.argmin((y / x.detach() - s.detach()).abs()))
    assert x.grad[0, k] != 0 and (x.grad[0, torch.arange(4) != k] == 0).all()


def similarity(batch, s, seed=7):
    """The batch seen in another world frame scaled by s: X' = s Q X + u (poses stay rigid)."""
    rng = np.random.default_rng(seed)
    Q = torch.tensor(Rotation.random(random_state=seed).as_matrix())
    u = torch.tensor(rng.normal(size=3))
    out = dict(batch)
    c2w = batch["cam2world"].clone()
    c2w[..., :3, :3] = Q @ c2w[..., :3, :3]
    c2w[..., :3, 3] = s * (c2w[..., :3, 3] @ Q.T) + u
    out["cam2world"] = c2w
    out["world_points"] = s * batch["world_points"] @ Q.T + u
    out["local_points"] = s * batch["local_points"]
    out["depth"] = s * batch["depth"]
    return out


def test_a_similarity_transformed_ground_truth_as_prediction_costs_nothing():
    batch = make_batch(B=2, N=4, H=6, W=7, invalid_share=0.0)
    moved = similarity(batch, 3.7)
    pred = {"local_points": moved["local_points"], "camera_poses": moved["cam2world"],
            "conf": torch.ones_like(batch["depth"])}
    got = mode_loss(pred, batch, CFG)
    assert got["camera"].item() < 1e-12
    assert got["depth"].item() < 1e-12
    # The normal term is not zero even then: at the zero-padded corners some of the four
    # cross products vanish (as published), and a zero normal has cosine 0 with anything.
    targets = normalize_targets(batch)
    G = targets["points_cam0"].numpy()
    floor = np.mean([np.mean([1 - np.mean(np.sum(ref_normals(G[b, j, ::st, ::st]) ** 2, -1)) for st in (1, 2, 4)])
                     for b in range(2) for j in range(4)])
    assert floor > 0
    np.testing.assert_allclose(got["pointmap"].item(), floor, rtol=1e-9)
    s_gt = normalize_targets(batch)["scale_gt"]
    torch.testing.assert_close(got["scale"], 1 / (3.7 * s_gt))


def test_losses_do_not_depend_on_the_world_frame_or_units_of_the_ground_truth():
    batch = make_batch(B=2, N=3, H=5, W=6)
    pred = make_pred(batch)
    a = mode_loss(pred, batch, CFG)
    b = mode_loss(pred, similarity(batch, 0.25, seed=11), CFG)
    for key in ("camera", "depth", "pointmap", "loss"):
        torch.testing.assert_close(a[key], b[key], rtol=1e-9, atol=1e-12)
    # nor on the predicted world frame (only relative predicted poses enter)
    moved = dict(pred)
    moved["camera_poses"] = similarity({**batch, "cam2world": pred["camera_poses"]}, 1.0, seed=5)["cam2world"]
    c = mode_loss(moved, batch, CFG)
    for key in ("camera", "pointmap"):
        torch.testing.assert_close(a[key], c[key], rtol=1e-9, atol=1e-12)


def test_batch_loss_is_the_mean_of_per_sequence_losses():
    batch = make_batch(B=3, N=3, H=5, W=6, seed=2)
    pred = make_pred(batch, seed=9)
    whole = mode_loss(pred, batch, CFG)
    parts = [mode_loss({k: v[b:b + 1] for k, v in pred.items()}, {k: v[b:b + 1] for k, v in batch.items()}, CFG)
             for b in range(3)]
    for key in ("camera", "depth", "pointmap", "loss"):
        torch.testing.assert_close(whole[key], torch.stack([p[key] for p in parts]).mean(), rtol=1e-12, atol=0)


def test_three_modes_share_one_normalisation():
    """The published bug divided mode 2/3 targets by s_gt again; here the same prediction
    scores the same in every mode, and the total is (1 + 1 + 10) times one mode's loss."""
    batch = make_batch(B=1, N=3, H=5, W=6, seed=5)
    batch = similarity(batch, 3.0)  # s_gt far from 1, where the bug would show
    pred = make_pred(batch, seed=2)
    total, logs = three_mode_loss({"causal": pred, "mixed": pred, "full": pred}, batch, CFG)
    one = mode_loss(pred, batch, CFG)["loss"]
    torch.testing.assert_close(total, 12 * one)
    assert logs["causal/loss"] == logs["mixed/loss"] == logs["full/loss"]
    assert set(logs) >= {"total", "full/camera", "mixed/depth", "causal/pointmap"}
    assert "local_points" in batch and torch.equal(batch["local_points"], similarity(make_batch(B=1, N=3, H=5, W=6, seed=5), 3.0)["local_points"])


def test_loss_weights_are_configurable():
    batch = make_batch(B=1, N=2, H=4, W=5)
    pred = make_pred(batch)
    base = mode_loss(pred, batch, CFG)
    cfg = LossConfig(camera_weight=1.0, depth_weight=0.0, pointmap_weight=0.0)
    torch.testing.assert_close(mode_loss(pred, batch, cfg)["loss"], base["camera"])


def test_point_normals_match_the_loop_reference():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(5, 6, 3))
    np.testing.assert_allclose(point_normals(torch.tensor(P)).numpy(), ref_normals(P), atol=1e-9)


def test_float32_inputs_give_a_float32_finite_loss_with_gradients():
    batch = {k: (v.float() if v.dtype == torch.float64 else v) for k, v in make_batch(B=1, N=3).items()}
    pred = {k: v.float().requires_grad_(True) for k, v in make_pred(make_batch(B=1, N=3)).items()}
    out = mode_loss(pred, batch, CFG)
    assert out["loss"].dtype == torch.float32 and torch.isfinite(out["loss"])
    out["loss"].backward()
    for k in ("local_points", "conf", "camera_poses"):
        assert torch.isfinite(pred[k].grad).all() and pred[k].grad.abs().sum() > 0, k


def test_beta_weights_the_full_mode_and_no_other():
    """Three different predictions: the total is L_causal + L_mixed + 10 L_full, computed here
    from three separate mode losses, and moving a prediction to another mode changes it (a test
    feeding one prediction to every mode cannot tell which mode carries beta)."""
    batch = make_batch(B=1, N=3, H=5, W=6, seed=7)
    preds = {m: make_pred(batch, seed=s) for m, s in (("causal", 1), ("mixed", 2), ("full", 3))}
    total, logs = three_mode_loss(preds, batch, CFG)
    per = {m: mode_loss(p, batch, CFG)["loss"] for m, p in preds.items()}
    assert len({round(float(v), 6) for v in per.values()}) == 3  # the three losses differ
    torch.testing.assert_close(total, per["causal"] + per["mixed"] + 10.0 * per["full"])
    swapped, _ = three_mode_loss({"causal": preds["full"], "mixed": preds["mixed"], "full": preds["causal"]}, batch, CFG)
    torch.testing.assert_close(swapped, per["full"] + per["mixed"] + 10.0 * per["causal"])
    for m in preds:
        torch.testing.assert_close(torch.as_tensor(logs[f"{m}/loss"], dtype=per[m].dtype), per[m].detach())
