# The published recipe (shared/reference/OFFICIAL_TRAINING.md section 3): the large network from
# Pi3 or SLAM-Former weights (`init`, required), the seven real datasets with the published
# per-epoch counts, plus HM3D sequences from `datagen` (our addition: the published config has no
# HM3D; 1500 a epoch is our choice), 518-wide buckets at 2:2:2:1:1:1, 12 views, bf16, AdamW
# (0.9, 0.95) at peak 1e-5 with 0.5 epochs of warmup and a cosine to 1e-8 over 10 epochs,
# weight decay 0.05 on weights only, clip 1.0, 1 sequence per GPU.
#   accelerate launch --multi_gpu --num_processes 8 -m training.train --config configs/train/paper.yaml \
#       data_root=/data init=/weights/pi3/model.safetensors out=/runs/paper
# Datasets are converted with `python -m training.data.convert` / generated with `python -m datagen`
# into ${data_root}/<name>.
# Loss: the published one (LossConfig defaults: confidence clamp, full normal term, camera 2000):
# it fine-tunes Pi3's trained heads. Training from random weights needs tiny.yaml's loss settings.
out: outputs/train/paper
data_root: /data
init: ""                     # required: set init=PATH
init_required: true
seed: 0
epochs: 10
batch_size: 1
num_workers: 8
save_every: 1000
eval_every: 2000
mixed_precision: bf16
model:
  size: large
  grad_checkpointing: true     # the published code checkpoints every decoder block
optim:
  lr: 1.0e-5
  min_lr: 1.0e-8
  warmup_epochs: 0.5
  betas: [0.9, 0.95]
  weight_decay: 0.05
  clip_grad: 1.0
data:
  sources:
    - {name: arkitscenes, paths: ["${data_root}/arkitscenes"], samples_per_epoch: 4500, num_views: 12, max_interval: 8}
    - {name: scannetpp, paths: ["${data_root}/scannetpp"], samples_per_epoch: 2250, num_views: 12, max_interval: 3}
    - {name: scannet, paths: ["${data_root}/scannet"], samples_per_epoch: 4500, num_views: 12, max_interval: 30}
    - {name: hypersim, paths: ["${data_root}/hypersim"], samples_per_epoch: 1200, num_views: 12, max_interval: 4}
    - {name: blendedmvs, paths: ["${data_root}/blendedmvs"], samples_per_epoch: 2250, num_views: 12, unordered_prob: 1.0}
    - {name: megadepth, paths: ["${data_root}/megadepth"], samples_per_epoch: 2250, num_views: 12, unordered_prob: 1.0}
    - {name: mvs_synth, paths: ["${data_root}/mvs_synth"], samples_per_epoch: 450, num_views: 12, max_interval: 4}
    - {name: hm3d, paths: ["${data_root}/hm3d"], samples_per_epoch: 1500, num_views: 12, max_interval: 8}
  buckets:
    resolutions: [[518, 392], [518, 336], [518, 294], [518, 266], [518, 210], [518, 154]]
    weights: [2, 2, 2, 1, 1, 1]
    zoom_px: 16
val:
  sources:
    - {name: hm3d_val, paths: ["${data_root}/hm3d_val"], samples_per_epoch: 64, num_views: 12, max_interval: 8}
  resolution: [518, 392]
logging:
  log_every: 20
