# FSDP2 (full shard) on one node with 8 GPUs, bf16. For the paper's 32 A100s use this file on each
# of 4 nodes with --num_machines 4 --num_processes 32 --machine_rank R --main_process_ip HOST (or
# scripts/slurm/train.sbatch, which sets them from SLURM).
#   accelerate launch --config_file configs/accelerate/fsdp_8gpu_bf16.yaml -m training.train \
#       --config configs/train/paper.yaml model.grad_checkpointing=true ...
# Weights, gradients and AdamW state are divided by the process count (python -m training.memory
# --accelerate-config configs/accelerate/fsdp_8gpu_bf16.yaml prints the figures); checkpoints are
# written by every process in parts (resume needs the same process count); out/model.safetensors
# is the whole model.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 1
num_processes: 8
machine_rank: 0
mixed_precision: bf16
gpu_ids: all
rdzv_backend: static
same_network: true
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: Block   # every encoder and decoder block is one unit, the rest the root's
  fsdp_reshard_after_forward: true            # full shard (ZeRO-3)
  fsdp_offload_params: false
  fsdp_state_dict_type: SHARDED_STATE_DICT
  fsdp_cpu_ram_efficient_loading: false
  # Activation checkpointing per block: model.grad_checkpointing=true in the train config (the
  # model's own, decoder blocks and heads; counted by training.memory); not a second time here.
  fsdp_activation_checkpointing: false
