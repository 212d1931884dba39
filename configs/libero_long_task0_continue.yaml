# The LIBERO-Long task-0 recipe continued: 1,200 more steps from the 600-step run of
# configs/libero_long_task0_tiny.yaml (same 50 demos and codec), a warm restart at a peak lr of
# 3e-4 (50 warm-up steps, cosine to 1e-5), self_keyframes sampled from the first step and refreshed
# every 300. scripts/multistage.sh libero_long_task0 runs it after the 600-step runs and ships its
# last checkpoints as checkpoints/libero_long_task0/{full,no_trace}; docs/results.md says what they do.
#   ivlr-gym train --config configs/libero_long_task0_continue.yaml --set model.variant=full \
#     --set model.init=runs/libero_long_task0/full/seed0/checkpoints/000600/pretrained_model \
#     --set out_dir=runs/libero_long_ft/full --seeds 0
out_dir: runs/libero_long_ft/full
seed: 0
batch_size: 32
max_steps: 1200
save_every: 200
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
  lr: 3.0e-4
  backbone_lr: 3.0e-4
  action_lr: 3.0e-4
  min_lr: 1.0e-5
  warmup_steps: 50
eval:
  env: null
  select: last
threads: 1
self_keyframes:
  fraction: 0.5
  start: 1
  every: 300
  samples: 2
