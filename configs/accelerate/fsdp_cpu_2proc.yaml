# FSDP2 (full shard) over two gloo processes on the CPU: what the tests run, and a way to check an
# FSDP set-up on a machine without GPUs.
#   accelerate launch --config_file configs/accelerate/fsdp_cpu_2proc.yaml -m training.train --config configs/train/tiny.yaml ...
# Each process holds half of every parameter, gradient and AdamW moment; each writes its own part
# of a checkpoint (model-<rank>.safetensors, optimizer-<rank>.*); out/model.safetensors is whole.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 1
num_processes: 2
machine_rank: 0
mixed_precision: "no"
use_cpu: false
rdzv_backend: static
same_network: true
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: Block   # every encoder and decoder block is one unit, the rest the root's
  fsdp_reshard_after_forward: true            # full shard (ZeRO-3): parameters gathered per block, freed after
  fsdp_offload_params: false
  fsdp_state_dict_type: SHARDED_STATE_DICT
  fsdp_cpu_ram_efficient_loading: false
  # Activation checkpointing per block is the train config's model.grad_checkpointing (the model's
  # own, decoder blocks and heads; what training.memory counts); turning it on here as well is refused.
  fsdp_activation_checkpointing: false
