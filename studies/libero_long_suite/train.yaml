# The LIBERO-Long suite policy (issue 42): one tiny IVLR model for all ten tasks, conditioned on
# the instruction, trained from scratch on the suite's DART demos (studies/libero_long_suite/
# collect.sh) with task 0's recipe: both cameras, self-generated keyframes, 4 actions executed per
# decode at evaluation. Three demos of every task are held out (data.val_demos_per_task): their
# losses in val.jsonl say whether `tiny` is big enough for ten tasks. The variant is set per arm
# in study.yaml (--set model.variant=...). A round is 1,000 steps (full ≈ 16 steps a minute
# beside no_trace's ≈ 43 here, after ≈ 25 minutes of codec fit and latents); the next round
# continues from its last checkpoint (model.init), as task 0's rounds did.
out_dir: runs/libero_long_suite/full
seed: 0
batch_size: 32
max_steps: 1000
save_every: 200
log_every: 10
data:
  demos: demos/libero_long_suite/libero10_64.hdf5
  queries_per_row: 8
  reasoning_fraction: 0.5
  val_demos_per_task: 3
  codec_fit_steps: 1500
  codec_fit_frames: 40000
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
  env: null          # evaluated apart on the official init states (study.yaml's eval steps)
  select: last
threads: 1           # two runs share the two cores
self_keyframes:     # from half the round, refreshed every 300 steps (task 0's rounds, scaled)
  fraction: 0.5
  start: 500
  every: 300
  samples: 2
