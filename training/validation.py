"""Validation during training: the three-mode losses and geometric metrics on held-out sequences.

Per mode: the losses (as in training), depth AbsRel and delta < 1.25 after a per-view median
scale fit, and the relative-pose errors over all ordered view pairs (rotation angle, and the
angle between translation directions, both in degrees; scale-free, as the model's frame is).
Beside them, `val/baseline/*`: the same metrics of the trivial predictors on the same views (a
constant depth map, identity poses: a camera that never moves), the floor a trained model must
beat. Identity poses have no translation direction: their `trans_dir_err_deg` is 90, the
expected angle of a random direction.
The loader is built from `val.sources` with one fixed resolution, no zoom, no colour jitter and
its own seed, so it reads the same views every time and never touches the training order.
"""
from __future__ import annotations

from collections import defaultdict

import torch

from slamformer.geometry import rotation_angle_deg, se3_inverse
from training.data.config import BucketConfig, DataConfig, JitterConfig
from training.data.loader import build_train_loader
from training.losses import MODE_NAMES, three_mode_loss


def val_data_config(cfg) -> DataConfig:
    """The validation DataConfig of a TrainConfig."""
    res = list(cfg.val.resolution) or list(cfg.data.buckets.resolutions[0])
    return DataConfig(sources=list(cfg.val.sources), buckets=BucketConfig(resolutions=[res], weights=[1.0], zoom_px=0),
                      jitter=JitterConfig(prob=0.0))


def build_val_loader(cfg, rank: int, world_size: int):
    return build_train_loader(val_data_config(cfg), rank=rank, world_size=world_size, epoch=0,
                              batch_size=cfg.val.batch_size, num_workers=0, seed=cfg.val.seed)


def depth_metrics(pred_depth: torch.Tensor, gt_depth: torch.Tensor, valid: torch.Tensor) -> dict[str, torch.Tensor]:
    """AbsRel and delta < 1.25 per view (B, N) after fitting s = median(gt / pred) per view.
    A view without valid pixels gives NaN (left out of the means)."""
    ratio = torch.where(valid, gt_depth / pred_depth.clamp_min(1e-8), torch.nan)
    scale = torch.nanmedian(ratio.flatten(2), dim=-1).values[..., None, None]
    pred = pred_depth * scale
    vf = valid.to(pred.dtype)
    n = vf.flatten(2).sum(-1)
    abs_rel = ((pred - gt_depth).abs() / gt_depth.clamp_min(1e-8) * vf).flatten(2).sum(-1) / n
    ratio_max = torch.maximum(pred / gt_depth.clamp_min(1e-8), gt_depth / pred.clamp_min(1e-8))
    delta1 = ((ratio_max < 1.25).to(pred.dtype) * vf).flatten(2).sum(-1) / n
    return {"abs_rel": abs_rel, "delta1": delta1}


def pose_metrics(pred_cam2world: torch.Tensor, gt_cam2world: torch.Tensor) -> dict[str, torch.Tensor]:
    """Mean over ordered pairs i != j of the relative rotation error (degrees) and the angle
    between relative translation directions (degrees), per sequence (B,)."""
    B, N = pred_cam2world.shape[:2]
    def rel(c2w):
        return se3_inverse(c2w)[:, :, None] @ c2w[:, None, :]   # camera j in camera i's frame
    rp, rg = rel(pred_cam2world.double()), rel(gt_cam2world.double())
    off = ~torch.eye(N, dtype=torch.bool, device=rp.device)
    rot = rotation_angle_deg(rp[..., :3, :3].transpose(-1, -2) @ rg[..., :3, :3])[:, off]
    tp, tg = rp[..., :3, 3][:, off], rg[..., :3, 3][:, off]
    cos = (tp * tg).sum(-1) / (tp.norm(dim=-1) * tg.norm(dim=-1)).clamp_min(1e-12)
    trans = torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))
    return {"rot_err_deg": rot.mean(-1), "trans_dir_err_deg": trans.mean(-1)}


def view_metrics(output: dict, batch: dict) -> dict[str, torch.Tensor]:
    """Depth (per view) and pose (per sequence) metrics of one mode's output on a batch."""
    return {**depth_metrics(output["local_points"][..., 2], batch["depth"], batch["valid"]),
            **pose_metrics(output["camera_poses"], batch["cam2world"])}


def baseline_metrics(batch: dict) -> dict[str, torch.Tensor]:
    """The same metrics for the floors of the same views: a constant depth map (after the same
    per-view scale fit) and a camera that never moves (identity poses)."""
    identity = torch.eye(4, dtype=torch.float64, device=batch["cam2world"].device).expand(batch["cam2world"].shape)
    return view_metrics({"local_points": torch.ones_like(batch["depth"])[..., None].expand(*batch["depth"].shape, 3),
                         "camera_poses": identity}, batch)


@torch.no_grad()
def validate(step_module, loader, cfg, accelerator) -> dict[str, float]:
    """Mean metrics over the validation loader, reduced over all processes. `step_module` is
    the unwrapped `ThreeModeStep` (no DDP: validation runs no collective inside forward)."""
    was_training = step_module.training
    step_module.eval()
    sums: dict[str, float] = defaultdict(float)
    counts: dict[str, float] = defaultdict(float)  # per key: a metric undefined for a sequence is left out
    sequences = 0
    device = accelerator.device
    loader.load_state_dict({**loader.state_dict(), "batches_consumed": 0})  # every validation reads it all
    for batch in loader:
        batch = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in batch.items()}
        with accelerator.autocast():
            outputs = step_module(batch["images"])
        with torch.autocast(device_type=device.type, enabled=False):
            outputs = {m: {k: v.float() for k, v in o.items()} for m, o in outputs.items()}
            _, logs = three_mode_loss(outputs, batch, cfg.loss)
            B = batch["images"].shape[0]
            for k, v in logs.items():
                sums[k] += float(v) * B
                counts[k] += B
            metrics = {mode: view_metrics(outputs[mode], batch) for mode in MODE_NAMES}
            metrics["baseline"] = baseline_metrics(batch)
            for name, values in metrics.items():
                for k, v in values.items():
                    per_seq = torch.nanmean(v.flatten(1), dim=1) if v.dim() > 1 else v
                    finite = torch.isfinite(per_seq)
                    sums[f"{name}/{k}"] += float(per_seq[finite].sum())
                    counts[f"{name}/{k}"] += float(finite.sum())
        sequences += batch["images"].shape[0]
    step_module.train(was_training)
    keys = sorted(sums)
    totals = torch.tensor([sums[k] for k in keys] + [counts[k] for k in keys] + [float(sequences)],
                          dtype=torch.float64, device=device)
    totals = accelerator.reduce(totals, reduction="sum")
    n = len(keys)
    result = {f"val/{k}": (float(totals[i]) / float(totals[n + i]) if totals[n + i] > 0 else float("nan"))
              for i, k in enumerate(keys)}
    return result | {"val/sequences": int(totals[-1])}

def slam_validation(model, cfg, accelerator) -> dict[str, float]:
    """The SLAM evaluation (`training.evaluate`: ATE, Chamfer, ...) on the first
    `val.slam_sequences` held-out sequences of the first validation source, on the main process
    (the runner is sequential); the others wait. Keyframes are the dataset's (a young model's
    own keyframe test may accept none), at the validation width."""
    from training.data.reader import index_source
    from training.evaluation import EvalConfig, evaluate_sequences

    result: dict[str, float] = {}
    if accelerator.is_main_process:
        source = cfg.val.sources[0]
        ids = [r.sequence_id for r in index_source(source)][: cfg.val.slam_sequences]
        eval_cfg = EvalConfig(keyframes="dataset", frontend_only=False, num_points=20_000,
                              gt_points_per_keyframe=2_000)
        eval_cfg.slam.image_width = int((cfg.val.resolution or cfg.data.buckets.resolutions[0])[0])
        was_training = model.training
        mean = evaluate_sequences(model.eval(), source.paths[0], ids, eval_cfg)["mean"]
        model.train(was_training)
        result = {f"val/slam/{k}": float(v) for k, v in mean.items() if isinstance(v, (int, float)) and v is not None}
    accelerator.wait_for_everyone()
    return result
