# accelerate launch --config_file configs/accelerate/ddp.yaml -m ivlr_gym.cli train --config CONFIG
# Data-parallel training on one node (set num_processes to the GPU count; num_machines,
# machine_rank and main_process_ip for several nodes). bf16 on GPUs.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
