# The LIBERO-Long task-0 recipe ("put both the alphabet soup and the tomato sauce in the basket";
# 520-step budget, two pick-and-place stages): the PushCube recipe (configs/pushcube_tiny.yaml: its
# header says why each setting departs from the paper's Appendix B) on 50 demos of the scripted
# LIBERO expert from *sampled* starts (`ivlr-gym collect --env IVLR-LiberoLong-v0 --tasks 0 -n 50
# --libero-init sampled --seed 1`), so the 50 official init states the report uses stay held out;
#   * 600 steps and self_keyframes from step 250, refreshed every 150, as for PushCube (what two
#     cores allowed for both variants beside the StackCube runs within a session);
#   * no evaluation during training: evaluate the last checkpoint apart on the official states
#     (`ivlr-gym eval --checkpoint ... --tasks 0`).
# checkpoints/libero_long_task0/{full,no_trace} are this recipe's seed 0; docs/results.md says what
# they do.
out_dir: runs/libero_long_task0/full
seed: 0
batch_size: 32
max_steps: 600
save_every: 100
log_every: 10
data:
  demos: demos/libero/libero10_task0_64.hdf5
  queries_per_row: 8
  reasoning_fraction: 0.5
  codec_fit_steps: 600
  codec_fit_frames: 20000
  codec_fit_batch: 32
model:
  preset: tiny
  variant: full
  overrides:
    observation_keys: [image, wrist_image]
optim:
  lr: 5.0e-4
  backbone_lr: 5.0e-4
  action_lr: 5.0e-4
  min_lr: 1.0e-5
  warmup_steps: 200
eval:
  env: null                      # no evaluation during training: the run folder stands for its last
  select: last                   # checkpoint; evaluate it apart on seed-0 episodes (compare_baselines)
threads: 1                       # two runs (full, no_trace) share the two cores
self_keyframes:
  fraction: 0.5
  start: 250
  every: 150
  samples: 2
