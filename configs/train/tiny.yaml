# The embedded default: a tiny SLAM-Former trained from scratch on the procedural dataset that
# `make demo` generates (outputs/demo/dataset), 224-wide buckets, a few minutes on two CPU cores.
# Whole sequences are held out for validation (every scene's trajectory *_001).
#   python -m training.train --config configs/train/tiny.yaml [key=value ...]
#   accelerate launch --multi_gpu --num_processes 2 -m training.train --config configs/train/tiny.yaml
# Every key is a field of training.config.TrainConfig.
out: outputs/train/tiny
seed: 0
max_steps: 150
batch_size: 1
num_workers: 1
save_every: 50
eval_every: 75
model:
  size: tiny
  init_std: 0                  # 0.02 * sqrt(1024 / 64) = 0.08: the published per-layer gain at width 64
  conv_point_head: true        # the V1.1 head: a random tiny model's linear patch head (64 -> 14x14 px per token) could not
                               # fit depth inside a patch (one-batch overfit stalled at 0.56 x constant depth; this head: 0.26 x)
  freeze_encoder: false        # a random encoder has nothing worth freezing
  freeze_register_token: false
optim:
  lr: 1.0e-3                   # a random tiny model, not fine-tuning: far above the paper's 1e-5
  min_lr: 1.0e-5
  warmup_epochs: 0.25
  clip_grad: 1.0
# From random weights, not fine-tuning: the three from-scratch departures of training/losses.py
# (the published values are for fine-tuning Pi3's trained heads; with them a random tiny model's
# depth stays at the constant-depth floor, issue 21). finetune.yaml keeps the published loss.
loss:
  conf_activation: 1+exp       # sigma = 1 + exp(raw confidence) (DUSt3R's): a gradient everywhere and every error
                               # weighted >= 1 (published: the raw value clamped at 1e-6)
  normal_weight: 0.1           # a random point head's normals are noise; the full term drowned the depth
  rotation_weight: 10.0        # 1-3 deg relative rotations sit deep in the smooth-L1's quadratic part
  camera_weight: 200.0         # published 2000: the camera term took the shared layers from the depth
data:
  sources:
    - name: procedural
      paths: [outputs/demo/dataset]
      exclude_sequences: ["*_001"]
      samples_per_epoch: 40
      num_views: 8
      max_interval: 3
  buckets:
    resolutions: [[224, 168], [224, 126]]
    weights: [2.0, 1.0]
    zoom_px: 8
val:
  sources:
    - name: procedural_val
      paths: [outputs/demo/dataset]
      sequences: ["*_001"]
      samples_per_epoch: 4
      num_views: 8
      max_interval: 3
  resolution: [224, 168]
logging:
  log_every: 5
