# finetune.yaml sized for one 24 GB GPU (RTX 3090 / 4090 / A5000 / L4): the large model with the
# frozen encoder, bf16 and every decoder block checkpointed, as finetune.yaml, and 10 views
# instead of 12, the fewest changes `python -m training.memory --gpu-gb 24` shows are needed
# at 518 px (at 12 views the peak is ~24.8 GB; 11 fit at 518x392 with no margin).
#   python -m training.memory --config configs/train/finetune_24gb.yaml --gpu-gb 24
#   python -m training.train --config configs/train/finetune_24gb.yaml data_root=/data init=CKPT out=/runs/ft24
# Fine-tuning on a new domain: one converted dataset (`training.data.convert --dataset folder|tum`)
# in ${data_root}/domain, with held-out sequences converted into ${data_root}/domain_val, plus a
# share of synthetic data (generated sequences in ${data_root}/synthetic) so the model does not
# forget; from a published or own checkpoint (`init`, required), at a lower LR for fewer steps.
# Validation runs on the initial weights too (val.at_start), so metrics.jsonl holds before/after.
#   python -m training.train --config configs/train/finetune.yaml data_root=/data init=/runs/paper/model.safetensors out=/runs/ft
# Loss: the published one (LossConfig defaults), checkpoint-compatible fine-tuning of trained heads.
# A checkpoint pretrained here with tiny.yaml's from-scratch loss settings keeps them: add
# loss.conf_activation=exp (its confidence head outputs log sigma), as benchmarks/learning.py does.
out: outputs/train/finetune_24gb
data_root: /data
init: ""                     # required: set init=PATH
init_required: true
seed: 0
max_steps: 2000
batch_size: 1
num_workers: 4
save_every: 250
eval_every: 500
mixed_precision: bf16
model:
  size: auto                   # from the init checkpoint (ours record it; published ones are large)
  grad_checkpointing: true
  freeze_camera_head: false
optim:
  lr: 5.0e-6
  min_lr: 1.0e-8
  warmup_epochs: 0.1
data:
  sources:
    - {name: domain, paths: ["${data_root}/domain"], samples_per_epoch: 800, num_views: 10, max_interval: 4}
    - {name: synthetic, paths: ["${data_root}/synthetic"], samples_per_epoch: 200, num_views: 10, max_interval: 4}
  buckets:
    resolutions: [[518, 392], [518, 336], [518, 294]]
    weights: [2, 2, 1]
    zoom_px: 16
val:
  sources:
    - {name: domain_val, paths: ["${data_root}/domain_val"], samples_per_epoch: 16, num_views: 10, max_interval: 4}
  resolution: [518, 392]
  at_start: true
