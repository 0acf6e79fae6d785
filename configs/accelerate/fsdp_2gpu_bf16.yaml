# FSDP2 (full shard) on one machine with 2 GPUs, bf16: e.g. two 24 GB cards, where sharding the
# weights, gradients and AdamW state leaves room for more views than one card holds.
#   accelerate launch --config_file configs/accelerate/fsdp_2gpu_bf16.yaml -m training.train \
#       --config configs/train/finetune_24gb.yaml init=/weights/slamformer.safetensors ...
# python -m training.memory --config ... --accelerate-config configs/accelerate/fsdp_2gpu_bf16.yaml
# prints the figures per GPU. Checkpoints are written by each process in parts (resume with the
# same process count); out/model.safetensors is the whole model.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 1
num_processes: 2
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
