# The paper's long-sequence stage (appendix): generated HM3D trajectories at 224 px with 32
# keyframes a sample, from a published checkpoint (`init`, required). No config, count or
# schedule was published for it: 3000 samples an epoch over 3 epochs at peak 1e-5 is our choice.
# Generate the data first:
#   python -m datagen generate --config configs/datagen/hm3d_224.yaml out=/data/hm3d_224 scenes.root=/datasets/hm3d
#   accelerate launch --multi_gpu --num_processes 8 -m training.train --config configs/train/hm3d_long.yaml \
#       data_root=/data init=/weights/slamformer/V1.1.pth out=/runs/hm3d_long
# Loss: the published one (fine-tuning trained heads); see tiny.yaml for training from random weights.
out: outputs/train/hm3d_long
data_root: /data
init: ""                     # required: set init=PATH
init_required: true
seed: 0
epochs: 3
batch_size: 1
num_workers: 8
save_every: 500
eval_every: 1000
mixed_precision: bf16
model:
  size: large
  grad_checkpointing: true
optim:
  lr: 1.0e-5
  min_lr: 1.0e-8
  warmup_epochs: 0.2
data:
  sources:
    - {name: hm3d_224, paths: ["${data_root}/hm3d_224"], exclude_sequences: ["*_000"], samples_per_epoch: 3000, num_views: 32, max_interval: 2}
  buckets:
    resolutions: [[224, 168], [224, 154], [224, 126]]
    weights: [2, 2, 1]
    zoom_px: 8
val:
  sources:
    - {name: hm3d_224_val, paths: ["${data_root}/hm3d_224"], sequences: ["*_000"], samples_per_epoch: 32, num_views: 32, max_interval: 2}
  resolution: [224, 168]
