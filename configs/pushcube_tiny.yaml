# The shipped PushCube recipe: the tiny preset trained from scratch on this CPU.
# Differences from the paper's Appendix B defaults, and why:
#   * learning rates 5e-4 (all groups) with a 200-step warm-up: Appendix B's 1e-5 / 2.5e-5 / 1e-4
#     fine-tune a pretrained 1.5 B model; a randomly initialised 3 M model needs larger steps;
#   * 1,000 steps instead of 40-100 k (what two cores allow for three training seeds per variant;
#     600 left the planner's keyframes half learnt: docs/results.md, issue 18);
#   * L_flow weighted 1.0, not Appendix B's 0.1 (a scale for fine-tuning a pretrained image
#     generator): a planner trained from scratch learns its keyframes about twice as fast;
#   * keyframe_residual (beyond the paper, issue 18): the flow head draws each keyframe as an
#     offset from o_0's latent, so the scene comes from the observation; drawn whole, the
#     keyframes fitted any episode about as well as their own (docs/results.md);
#   * self_keyframes (beyond the paper, issue 18): from step 250, half the action rows condition on
#     the keyframes the model itself samples from each demo's o_0 (refreshed every 150 steps), so
#     the decoder meets at training the sampled keyframes it acts on — docs/results.md for what
#     it measured; checkpoints/pushcube_selfkf is this recipe's seed 0 (full and no_trace);
#   * no evaluation during training, and the last checkpoint is what ships (select: last): a
#     best-of-10-episodes pick regressed from 40 % at selection to 22 % on 50 fresh episodes;
#     select: best needs eval.env and eval.episodes >= 30 on seeds other than the report's.
out_dir: runs/pushcube/full
seed: 0
batch_size: 32
max_steps: 1000
save_every: 100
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
    keyframe_residual: true
optim:
  lr: 5.0e-4
  backbone_lr: 5.0e-4
  action_lr: 5.0e-4
  min_lr: 1.0e-5
  warmup_steps: 200
loss:
  flow: 1.0
eval:
  env: null                      # no evaluation during training: the run folder stands for its last
  select: last                   # checkpoint; evaluate it apart on seed-0 episodes (compare_baselines)
threads: 1                       # two runs (full, no_trace) share the two cores
self_keyframes:
  fraction: 0.5
  start: 250
  every: 150
  samples: 2
