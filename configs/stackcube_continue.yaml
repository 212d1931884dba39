# StackCube on many more demos (issue 18): the shipped 800-step pair (checkpoints/stackcube/*,
# configs/stackcube_tiny.yaml on 100 demos of seed 1) fine-tuned on ~400 demos — seeds 1 and 3,
# collected with `--after-success 10` so the release spans several actions, merged into one file
# (`ivlr-gym convert merge`) — against the memorisation measured at 100 demos (a held-out start
# never led to a grasp). With the two switches the 100-demo fine-tunes needed to let go: the
# gripper as a two-way choice (binary_action_dims: [6]) and the padded chunk steps in L_action
# (hold_last_action). A warm restart at peak lr 3e-4 (50 warm-up steps, cosine to 1e-5);
# self_keyframes from the first step, one sample per demo (the bank covers 4x the demos),
# refreshed every 500. scripts/stackcube_more_demos.sh runs it end to end.
out_dir: runs/stackcube_more/full
seed: 0
batch_size: 32
max_steps: 1500
save_every: 250
log_every: 10
data:
  demos: demos/stackcube_as10/stackcube_64.hdf5
  queries_per_row: 8
  reasoning_fraction: 0.5
  hold_last_action: true
  codec_fit_steps: 600
  codec_fit_frames: 20000
  codec_fit_batch: 32
model:
  preset: tiny
  variant: full
  overrides:
    observation_keys: [image, wrist_image]
    binary_action_dims: [6]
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
  every: 500
  samples: 1
