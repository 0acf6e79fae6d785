# One GPU, bf16 autocast: accelerate launch --config_file configs/accelerate/1gpu_bf16.yaml -m training.train ...
compute_environment: LOCAL_MACHINE
distributed_type: "NO"
num_machines: 1
num_processes: 1
mixed_precision: bf16
gpu_ids: "0"
