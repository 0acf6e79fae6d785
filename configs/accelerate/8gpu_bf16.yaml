# One node with 8 GPUs, bf16 (the paper ran 32 A100s: use --num_machines 4 --machine_rank R
# --main_process_ip HOST with the same file on each node, or torchrun).
#   accelerate launch --config_file configs/accelerate/8gpu_bf16.yaml -m training.train --config configs/train/paper.yaml ...
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
machine_rank: 0
mixed_precision: bf16
gpu_ids: all
rdzv_backend: static
same_network: true
