# Two gloo processes on the CPU (what the tests run): accelerate launch --config_file configs/accelerate/cpu_2proc.yaml -m training.train ...
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 2
machine_rank: 0
main_training_function: main
mixed_precision: "no"
use_cpu: false
gpu_ids: all
rdzv_backend: static
same_network: true
