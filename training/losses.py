"""The published SLAM-Former training losses, term for term, with three deliberate departures.

Source: the official `training` branch, `losses.py` (`DistillLoss.compute_loss`, lines
1343-1541), `normalization.py`, `alignment.py`; every fact is in
`shared/reference/OFFICIAL_TRAINING.md` section 2, whose numbering the functions below follow.

One mode's loss (`mode_loss`), for predictions of one attention mode against ground truth:

    L_mode = w_camera * L_camera + w_depth * L_depth + w_pointmap * L_pointmap
           = 2000 * L_camera + 20 * L_depth + 10 * L_pointmap              (published weights)

and the iteration's objective (`three_mode_loss`): L = L_causal + L_mixed + beta * L_full,
beta = 10 (paper: L_all = L1 + L2 + beta L3).

- 2.1 GT normalisation (`normalize_targets`): extrinsics relative to camera 0, world points in
  camera 0's frame, all lengths divided by s_gt = the mean distance of the valid points from
  camera 0 (clamped to [1e-6, 1e6]); NaN/inf replaced by 0.
- 2.2 s* (`l1_scale`): the exact minimiser of sum_i w_i |s x_i - y_i| over every coordinate of
  every pixel of a sequence, x = predicted local points, y = normalised GT local points,
  w = valid mask: the weighted median of y_i / x_i with weights w_i |x_i|. Not detached (the
  gradient flows into the one selected coordinate), as published.
- 2.3 camera (`camera_loss`): relative poses E_i E_j^-1 of all ordered pairs (i = j included),
  translation (predicted one times s*) and w >= 0 xyzw quaternion, smooth-L1 with delta 0.1.
- 2.4 depth (`depth_loss`): per view, confidence-weighted L1 of s* z_pred against depth, plus an
  unweighted L1 on forward differences (where both pixels are valid), minus alpha mean log conf.
- 2.5 pointmap (`pointmap_loss`): points of every view in view 0's frame (predicted poses for
  the prediction, scaled by s*; GT poses for the target), confidence-weighted L1 plus a
  multi-scale normal term (strides 1, 2, 4; no mask, no confidence) minus alpha mean log conf.

Departures, all deliberate:
1. The published code writes normalised GT back into the view dicts shared by the three mode
   calls, so mode 2 sees local GT / s_gt^2 and mode 3 / s_gt^3 (OFFICIAL_TRAINING.md 2.1,
   "Known bug"). Here the GT is normalised once, on copies (`normalize_targets`), and every
   mode is scored against the same targets.
2. The published s* is one scalar over the whole batch, and the depth/pointmap means run over
   all (B, H, W) pixels of a view. Here s* and every mean are per sequence and the batch loss
   is the mean of the B per-sequence losses, so 2 GPUs x 1 sequence gives the same gradient as
   1 GPU x 2 sequences. (With the published batch of 1 per GPU both readings coincide.)

3. Training from random weights (`conf_activation`, `normal_weight`; `configs/train/tiny.yaml`
   sets them, with `rotation_weight` 10 and `camera_weight` 200; the fine-tuning configs keep
   the published values). The published loss takes the raw confidence output as sigma,
   clamped at `conf_min` = 1e-6. A fine-tuned Pi3 head starts with sensible values; a random
   head outputs ~1e-4 around 0, so about half the pixels sit at the clamp (no gradient, weight
   1e-6 on their depth error) and the rest have sigma ~1e-4, where -alpha log sigma has slope
   alpha / sigma ~ 1e3: the confidence took the gradient of every shared layer and the depth
   did not learn (single-batch overfit, depth-only loss, 40 steps: AbsRel 0.311 -> 0.302
   published, -> 0.138 with sigma = 1). `exp` reads the output as log sigma (sigma = exp(c),
   regulariser -alpha c); `1+exp` is DUSt3R's sigma = 1 + exp(c) (regulariser -alpha
   softplus(c)), which keeps every error weighted >= 1 and fit depth better in the same budget
   (depth-only overfit, 200 steps: 0.094 vs 0.128 for `exp`, const 0.164). `normal_weight`
   scales the pointmap's normal term: a random point head predicts nearly collinear points
   (x, y ~ 0), whose normals are noise, and the term's gradient into the point head was 30x
   the depth term's at initialisation (with it at 1, depth stayed at the floor for 300 steps;
   at 0.1 it learned from step ~150).

The loss computes in the dtype of its inputs (float64 in, float64 maths: tests check it
tightly); the trainer casts model outputs to float32 and runs it with autocast off, as
published. Imports torch and `slamformer.geometry` only.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

import torch
import torch.nn.functional as F

from slamformer.geometry import matrix_to_quat_xyzw, se3_inverse

MODE_NAMES = ("causal", "mixed", "full")


@dataclass
class LossConfig:
    """Weights and constants of the loss (defaults: the published values)."""

    camera_weight: float = 2000.0   # 20 * lambda (lambda = 100 camera vs depth)
    depth_weight: float = 20.0
    pointmap_weight: float = 10.0   # half the depth weight
    full_mode_weight: float = 10.0  # beta: L = L_causal + L_mixed + beta * L_full
    causal_mode_weight: float = 1.0
    mixed_mode_weight: float = 1.0
    huber_delta: float = 0.1        # camera loss smooth-L1 threshold
    translation_weight: float = 1.0
    rotation_weight: float = 1.0
    conf_alpha: float = 0.1         # weight of -mean(log conf)
    conf_min: float = 1e-6          # confidence clamp before weighting and log (conf_activation: clamp)
    # How the raw confidence output becomes sigma: "clamp" (published: sigma = max(c, conf_min),
    # for fine-tuning published weights) or "exp" (sigma = exp(c): training from random weights).
    conf_activation: str = "clamp"
    normal_weight: float = 1.0      # multiplies the pointmap's normal term (published: 1)
    normal_strides: List[int] = field(default_factory=lambda: [1, 2, 4])
    normal_eps: float = 1e-6
    scale_clamp: float = 1e-7       # |x| floor in the weighted median for s*


# ---------------------------------------------------------------- 2.1 GT normalisation
def normalize_targets(batch: dict) -> dict:
    """Normalised ground truth of a batch (new tensors; `batch` is not modified).

    batch: `depth` (B,N,H,W), `valid` (B,N,H,W) bool, `cam2world` (B,N,4,4),
    `local_points` (B,N,H,W,3), optionally `world_points` (B,N,H,W,3) (else computed from the
    local points and poses; `K` is not needed).
    Returns `world2cam` (B,N,4,4, relative to camera 0, translation / s_gt), `depth`,
    `local_points`, `points_cam0` (B,N,H,W,3, all / s_gt), `valid`, `scale_gt` (B,)."""
    valid = batch["valid"].bool()
    cam2world = batch["cam2world"]
    dtype = batch["local_points"].dtype
    cam2world = cam2world.to(dtype)
    world2cam = se3_inverse(cam2world)
    # E'_i = E_i E_0^-1: camera 0 becomes the identity; its frame is the normalised world.
    world2cam_rel = world2cam @ cam2world[:, :1]
    local = batch["local_points"].to(dtype)
    if batch.get("world_points") is not None:   # as published: the world points, moved into camera 0's frame
        points_cam0 = (torch.einsum("bij,bnhwj->bnhwi", world2cam[:, 0, :3, :3], batch["world_points"].to(dtype))
                       + world2cam[:, 0, None, None, None, :3, 3])
    else:
        cam2cam0 = world2cam[:, :1] @ cam2world                  # camera i -> camera 0
        points_cam0 = (torch.einsum("bnij,bnhwj->bnhwi", cam2cam0[..., :3, :3], local)
                       + cam2cam0[:, :, None, None, :3, 3])
    vf = valid.to(dtype)
    dist = (points_cam0.norm(dim=-1) * vf).flatten(1).sum(1)
    scale_gt = (dist / (vf.flatten(1).sum(1) + 1e-3)).clamp(1e-6, 1e6)  # one value per sequence
    s4 = scale_gt[:, None, None, None]
    world2cam_rel = world2cam_rel.clone()
    world2cam_rel[..., :3, 3] = world2cam_rel[..., :3, 3] / scale_gt[:, None, None]
    out = {
        "world2cam": world2cam_rel,
        "depth": batch["depth"].to(dtype) / s4,
        "local_points": local / s4[..., None],
        "points_cam0": points_cam0 / s4[..., None],
        "valid": valid,
        "scale_gt": scale_gt,
    }
    for k in ("world2cam", "depth", "local_points", "points_cam0"):
        out[k] = torch.nan_to_num(out[k], nan=0.0, posinf=0.0, neginf=0.0)
    return out


# ---------------------------------------------------------------- 2.2 scale s*
def l1_scale(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor, x_min: float = 1e-7) -> torch.Tensor:
    """Per-sequence exact argmin_s sum_i w_i |s x_i - y_i|.

    pred, target: (B, ...) values x, y (e.g. (B,N,H,W,3)); weight: (B, ...) broadcastable to
    them (e.g. the valid mask (B,N,H,W,1)). Returns s* (B,). Since |s x - y| = |x| |s - y/x|,
    s* is the weighted median of r = y/x with weights w |x|: sort r and take the first r_k at
    which the derivative sum_{j<=k} w_j - sum_{j>k} w_j becomes >= 0. Signs are folded into y
    and |x| is floored at `x_min`, as published."""
    B = pred.shape[0]
    weight = weight.to(pred.dtype).expand_as(pred)
    x = pred.reshape(B, -1)
    y = target.reshape(B, -1)
    y = torch.where(x < 0, -y, y)
    x = x.abs().clamp_min(x_min)
    w = weight.reshape(B, -1) * x
    ratio = y / x
    order = torch.argsort(ratio.detach(), dim=1)
    r_sorted = torch.gather(ratio, 1, order)
    w_sorted = torch.gather(w.detach(), 1, order)
    cum = torch.cumsum(w_sorted, dim=1)
    derivative = 2 * cum - cum[:, -1:]
    k = torch.argmax((derivative >= 0).to(torch.int8), dim=1)  # first index where it holds
    return torch.gather(r_sorted, 1, k[:, None])[:, 0]


# ---------------------------------------------------------------- 2.3 camera
def smooth_l1(e: torch.Tensor, delta: float) -> torch.Tensor:
    """The published Huber form: 0.5 e^2 / delta where |e| <= delta, |e| - 0.5 delta elsewhere."""
    a = e.abs()
    return torch.where(a <= delta, 0.5 * e * e / delta, a - 0.5 * delta)


def relative_poses(world2cam: torch.Tensor) -> torch.Tensor:
    """All ordered pairs Rel_ij = E_i E_j^-1 of (B,N,4,4) extrinsics -> (B, N*N, 4, 4) (i-major)."""
    B, N = world2cam.shape[:2]
    rel = world2cam[:, :, None] @ se3_inverse(world2cam)[:, None, :]
    return rel.reshape(B, N * N, 4, 4)


def camera_loss(pred_cam2world: torch.Tensor, target_world2cam: torch.Tensor, scale: torch.Tensor,
                cfg: LossConfig) -> torch.Tensor:
    """Per-sequence camera loss (B,): smooth-L1 mean over the (N*N, 3) relative translations
    (prediction times s*) plus the mean over the (N*N, 4) quaternions."""
    pred_rel = relative_poses(se3_inverse(pred_cam2world))
    gt_rel = relative_poses(target_world2cam)
    t_pred = pred_rel[..., :3, 3] * scale[:, None, None]
    q_pred = matrix_to_quat_xyzw(pred_rel[..., :3, :3])
    q_gt = matrix_to_quat_xyzw(gt_rel[..., :3, :3])
    loss_t = smooth_l1(t_pred - gt_rel[..., :3, 3], cfg.huber_delta).flatten(1).mean(1)
    loss_q = smooth_l1(q_pred - q_gt, cfg.huber_delta).flatten(1).mean(1)
    return cfg.translation_weight * loss_t + cfg.rotation_weight * loss_q


# ---------------------------------------------------------------- shared pieces of 2.4 / 2.5
def _view_mask(valid: torch.Tensor) -> torch.Tensor:
    """(B,N,H,W) valid mask with an all-invalid view replaced by all ones (published rule)."""
    empty = ~valid.flatten(2).any(-1)
    return valid | empty[..., None, None]


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B,N): mean over (H, W) of values (B,N,H,W) where mask (B,N,H,W) holds."""
    m = mask.to(values.dtype)
    return (values * m).flatten(2).sum(-1) / m.flatten(2).sum(-1)


CONF_ACTIVATIONS = ("clamp", "exp", "1+exp")
EXP_CONF_MAX = 20.0  # log sigma cap for conf_activation "exp" (sigma <= 4.9e8: no overflow)


def conf_sigma(conf: torch.Tensor, cfg: LossConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(sigma, log sigma) of the raw confidence output under `cfg.conf_activation`."""
    if cfg.conf_activation == "exp":
        log_sigma = conf.clamp(max=EXP_CONF_MAX)
        return torch.exp(log_sigma), log_sigma
    if cfg.conf_activation == "1+exp":   # DUSt3R's: sigma >= 1, every error keeps at least weight 1
        c = conf.clamp(max=EXP_CONF_MAX)
        return 1.0 + torch.exp(c), F.softplus(c)
    if cfg.conf_activation != "clamp":
        raise ValueError(f"loss.conf_activation: {cfg.conf_activation!r} is not one of {CONF_ACTIVATIONS}")
    sigma = conf.clamp_min(cfg.conf_min)
    return sigma, torch.log(sigma)


def _conf_terms(abs_err: torch.Tensor, conf: torch.Tensor, mask: torch.Tensor, cfg: LossConfig):
    """(main, reg), each (B,N): mean over valid pixels of sigma * err, and -alpha mean log sigma."""
    sigma, log_sigma = conf_sigma(conf, cfg)
    return _masked_mean(sigma * abs_err, mask), -cfg.conf_alpha * _masked_mean(log_sigma, mask)


def gradient_l1(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B,N): the depth loss's gradient term. Forward differences at pixels (0..H-2, 0..W-2),
    counted where both pixels are valid (0 elsewhere), mean over all those positions, averaged
    over x and y. Not confidence-weighted."""
    def dx(t):
        return t[..., :-1, 1:] - t[..., :-1, :-1]

    def dy(t):
        return t[..., 1:, :-1] - t[..., :-1, :-1]

    v = valid
    mx = (v[..., :-1, 1:] & v[..., :-1, :-1]).to(pred.dtype)
    my = (v[..., 1:, :-1] & v[..., :-1, :-1]).to(pred.dtype)
    gx = ((dx(pred) - dx(target)).abs() * mx).flatten(2).mean(-1)
    gy = ((dy(pred) - dy(target)).abs() * my).flatten(2).mean(-1)
    return (gx + gy) / 2


def _cross(a: tuple, b: tuple) -> tuple:
    """Cross product of vectors given as coordinate planes (x, y, z): elementwise on whole
    images, several times faster than `linalg.cross` on a trailing dimension of 3."""
    ax, ay, az = a
    bx, by, bz = b
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


def point_normals(points: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Four unit normals per pixel of a pointmap (..., H, W, 3) -> (4, ..., H, W, 3): the cross
    products up x left, left x down, down x right, right x up of neighbour differences, with
    zero padding at the border (as published)."""
    planes = normal_planes(points, eps)
    return torch.stack([torch.stack(n, dim=-1) for n in planes])


def normal_planes(points: torch.Tensor, eps: float = 1e-6) -> list[tuple]:
    """`point_normals` as four (nx, ny, nz) triples of (..., H, W) planes."""
    pad = F.pad(points, (0, 0, 1, 1, 1, 1))  # pads W then H of (..., H, W, 3)
    pad = [pad[..., c].contiguous() for c in range(3)]
    centre = [c[..., 1:-1, 1:-1] for c in pad]

    def towards(rows, cols):
        return tuple(c[..., rows, cols] - m for c, m in zip(pad, centre))

    inner = slice(1, -1)
    up, left = towards(slice(None, -2), inner), towards(inner, slice(None, -2))
    down, right = towards(slice(2, None), inner), towards(inner, slice(2, None))
    out = []
    for a, b in ((up, left), (left, down), (down, right), (right, up)):
        n = _cross(a, b)
        # max(|n|, eps) as sqrt(max(|n|^2, eps^2)): no infinite sqrt slope at a zero normal
        norm = torch.sqrt((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).clamp_min(eps * eps))
        out.append(tuple(c / norm for c in n))
    return out


def normal_loss(pred_points: torch.Tensor, target_points: torch.Tensor, cfg: LossConfig,
                target_planes: dict | None = None) -> torch.Tensor:
    """(B,N): 1 - mean cosine similarity of the four normals of pred and target pointmaps
    (B,N,H,W,3), no mask, no confidence, averaged over the strides. `target_planes` caches
    the target's normals per stride (the same targets serve the three modes)."""
    terms = []
    for s in cfg.normal_strides:
        n_pred = normal_planes(pred_points[..., ::s, ::s, :], cfg.normal_eps)
        if target_planes is not None and s in target_planes:
            n_gt = target_planes[s]
        else:
            n_gt = normal_planes(target_points[..., ::s, ::s, :], cfg.normal_eps)
            if target_planes is not None:
                target_planes[s] = n_gt
        cos = sum(p[0] * g[0] + p[1] * g[1] + p[2] * g[2] for p, g in zip(n_pred, n_gt)) / 4  # (B,N,h,w)
        terms.append(1 - cos.flatten(2).mean(-1))
    return torch.stack(terms).mean(0)


# ---------------------------------------------------------------- 2.4 depth
def depth_loss(pred: dict, target: dict, scale: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """Per-sequence depth loss (B,): mean over the N views of main + gradient + regulariser."""
    z = pred["local_points"][..., 2] * scale[:, None, None, None]
    gt = target["depth"]
    mask = _view_mask(target["valid"])
    main, reg = _conf_terms((z - gt).abs(), pred["conf"], mask, cfg)
    grad = gradient_l1(z, gt, target["valid"])
    return (main + grad + reg).mean(1)


# ---------------------------------------------------------------- 2.5 pointmap
def pointmap_target(target: dict) -> torch.Tensor:
    """GT pointmaps in view 0's frame: Rel_0j applied to the normalised local points (the
    camera centre where invalid), as published."""
    gt_cam2cam0 = target["world2cam"][:, :1] @ se3_inverse(target["world2cam"])
    return (torch.einsum("bnij,bnhwj->bnhwi", gt_cam2cam0[..., :3, :3], target["local_points"])
            + gt_cam2cam0[:, :, None, None, :3, 3])


def pointmap_loss(pred: dict, target: dict, scale: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """Per-sequence pointmap loss (B,) in view 0's frame: mean over the N views of
    main (3 coordinates) + normal term + regulariser."""
    c2w = pred["camera_poses"]
    pred_cam2cam0 = se3_inverse(c2w[:, :1]) @ c2w              # inverse(g*_0) g*_j
    s = scale[:, None, None, None, None]
    pts = (torch.einsum("bnij,bnhwj->bnhwi", pred_cam2cam0[..., :3, :3], pred["local_points"])
           + pred_cam2cam0[:, :, None, None, :3, 3]) * s
    # GT: Rel_0j applied to the normalised local points (the camera centre where invalid).
    gt = target.get("pointmap_cam0")
    if gt is None:
        gt = pointmap_target(target)
    mask = _view_mask(target["valid"])
    main, reg = _conf_terms((pts - gt).abs().mean(-1), pred["conf"], mask, cfg)
    normal = normal_loss(pts, gt, cfg, target.get("normal_planes")) if cfg.normal_weight else 0.0
    return (main + cfg.normal_weight * normal + reg).mean(1)


# ---------------------------------------------------------------- assembly
def mode_loss(pred: dict, batch: dict, cfg: LossConfig | None = None, targets: dict | None = None) -> dict:
    """The loss of one mode's predictions.

    pred: a model output dict (`local_points` (B,N,H,W,3), `conf` (B,N,H,W), `camera_poses`
    (B,N,4,4) cam2world); batch: the loader's `depth`, `valid`, `cam2world`, `local_points`
    (and `K`, `world_points`, unused). `targets` (from `normalize_targets(batch)`) may be
    passed so that several modes share one normalisation.
    Returns `loss` (weighted, scalar), `camera`, `depth`, `pointmap` (unweighted, means over the
    batch), `scale` (s*, (B,)) and the per-sequence `loss_per_sequence` (B,)."""
    cfg = cfg or LossConfig()
    targets = targets if targets is not None else normalize_targets(batch)
    dtype = targets["local_points"].dtype
    pred = {k: pred[k].to(dtype) for k in ("local_points", "conf", "camera_poses")}
    scale = l1_scale(pred["local_points"], targets["local_points"], targets["valid"][..., None], cfg.scale_clamp)
    cam = camera_loss(pred["camera_poses"], targets["world2cam"], scale, cfg)
    dep = depth_loss(pred, targets, scale, cfg)
    pmap = pointmap_loss(pred, targets, scale, cfg)
    per_seq = cfg.camera_weight * cam + cfg.depth_weight * dep + cfg.pointmap_weight * pmap
    return {"loss": per_seq.mean(), "camera": cam.mean(), "depth": dep.mean(), "pointmap": pmap.mean(),
            "scale": scale, "loss_per_sequence": per_seq}


def three_mode_loss(outputs: dict, batch: dict, cfg: LossConfig | None = None) -> tuple[torch.Tensor, dict]:
    """L = w_c L_causal + w_m L_mixed + beta L_full over `{"causal": o1, "mixed": o2, "full": o3}`,
    all against the same targets, normalised once. Returns (total, logs) with logs holding
    detached scalars `<mode>/{loss,camera,depth,pointmap}` and `total`."""
    cfg = cfg or LossConfig()
    targets = normalize_targets(batch)
    # Shared by the three modes: the GT pointmaps and their normals, computed once.
    targets["pointmap_cam0"] = pointmap_target(targets)
    targets["normal_planes"] = {}
    weights = {"causal": cfg.causal_mode_weight, "mixed": cfg.mixed_mode_weight, "full": cfg.full_mode_weight}
    total = 0.0
    logs: dict[str, torch.Tensor] = {}
    for name in MODE_NAMES:
        if name not in outputs:
            raise KeyError(f"three_mode_loss: no outputs for mode {name!r} (got {sorted(outputs)})")
        terms = mode_loss(outputs[name], batch, cfg, targets=targets)
        total = total + weights[name] * terms["loss"]
        for k in ("loss", "camera", "depth", "pointmap"):
            logs[f"{name}/{k}"] = terms[k].detach()
    logs["total"] = total.detach()
    return total, logs
