# The StackCube recipe (grasp a cube, lift it, place it on the other; 200-step budget): the
# PushCube recipe (configs/pushcube_tiny.yaml: learning rates, self_keyframes, last checkpoint;
# its header says why each departs from the paper's Appendix B) on 100+ demos of the scripted
# expert (`ivlr-gym collect --env IVLR-ManiSkill-StackCube-v0 -n 100 --seed 1`), with
#   * 800 steps (what two cores allow for both variants within a session; the paper: 40-100 k),
#     self_keyframes from step 300, refreshed every 150;
#   * no evaluation during training (eval.env null): evaluate the last checkpoint apart on seed-0
#     episodes, never used by the demos (seed 1).
# checkpoints/stackcube/{full,no_trace} are this recipe's seed 0; docs/results.md says what they do.
out_dir: runs/stackcube/full
seed: 0
batch_size: 32
max_steps: 800
save_every: 100
log_every: 10
data:
  demos: demos/stackcube/stackcube_64.hdf5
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
  start: 300
  every: 150
  samples: 2
