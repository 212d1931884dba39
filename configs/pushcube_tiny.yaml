# The shipped PushCube recipe: the tiny preset trained from scratch on this CPU.
# Differences from the paper's Appendix B defaults, and why:
#   * learning rates 5e-4 (all groups) with a 200-step warm-up: Appendix B's 1e-5 / 2.5e-5 / 1e-4
#     fine-tune a pretrained 1.5 B model; a randomly initialised 3 M model needs larger steps;
#   * a few thousand steps instead of 40-100 k (what two cores allow);
#   * eval every 500 steps with 10 episodes instead of every 100 (an episode costs seconds here);
#     they only log (select: last): the last checkpoint is what the run folder stands for and what
#     ships — a best-of-10-episodes pick regressed from 40 % at selection to 22 % on 50 fresh
#     episodes. eval.env is optional (--set eval.env=null skips these evaluations); select: best
#     needs eval.episodes >= 30.
out_dir: runs/pushcube/full
seed: 0
batch_size: 32
max_steps: 2000
save_every: 500
log_every: 10
data:
  demos: demos/pushcube/pushcube_64.hdf5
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
  env: IVLR-ManiSkill-PushCube-v0
  env_kwargs: {image_size: 64}   # the demos' frame size
  episodes: 10
  every: 500
  seed: 1000                     # episodes apart from the demos (seed 1) and the report (seed 0)
  select: last                   # checkpoints/last, not the best of these small evaluations
threads: 1                       # two runs (full, no_trace) share the two cores
