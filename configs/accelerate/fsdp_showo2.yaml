# accelerate launch --config_file configs/accelerate/fsdp_showo2.yaml -m ivlr_gym.cli train --config CONFIG
# FSDP for the showo2-1.5b preset on one node of 8 GPUs (set num_processes / num_machines for yours).
# Written from accelerate's documented FSDP options; not run on these CPU-only machines.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
main_training_function: main
fsdp_config:
  fsdp_version: 1
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: Qwen2DecoderLayer,SiglipEncoderLayer,ModulatedBlock  # LM, semantic path, flow head
  fsdp_sharding_strategy: FULL_SHARD
  fsdp_backward_prefetch: BACKWARD_PRE
  fsdp_state_dict_type: SHARDED_STATE_DICT
  fsdp_use_orig_params: true
  fsdp_sync_module_states: true
  fsdp_cpu_ram_efficient_loading: false
