# One IVLR policy for all ten LIBERO-Long tasks and its Table 3 (issue 42). Run it all with
#   ivlr-gym study run studies/libero_long_suite/study.yaml
# or a part with --only (e.g. --only expert-official,expert-sampled); every step resumes.
study: libero_long_suite
question: >-
  Does one trace-conditioned policy over the whole suite beat its no-trace twin on the official
  protocol (paper Table 3: full 92.4, vision only 68.4, text only 62.0, no trace 37.7), and do its
  keyframes carry anything its captions and the live frame do not?
vars:
  demos: demos/libero_long_suite/libero10_64.hdf5
  runs: runs/libero_long_suite
  config: studies/libero_long_suite/train.yaml
  # official init states, budgets and success; frames drawn with the decimated meshes the demos
  # were drawn with (same physics, ≈ 5x cheaper renders; eval-full-official-meshes checks the gap)
  official: --env IVLR-LiberoLong-v0 --episodes 10 --workers 2 --no-progress --env-kwarg low_poly_meshes=true
  ivlr: --policy-kwarg n_action_steps=4
steps:
  # the expert's ceiling: official init states 0-9 and 10 sampled starts (eval seed 7) of every task
  - name: expert-official
    run: ivlr-gym eval --policy libero-expert {official} --out {runs}/eval/expert
  - name: expert-sampled
    run: ivlr-gym eval --policy libero-expert {official} --seed 7 --env-kwarg init_states=sampled --out {runs}/eval/expert_sampled
  - name: collect
    run: bash studies/libero_long_suite/collect.sh
  - name: traces
    run: ivlr-gym traces build {demos} --max-stages 8
    creates: demos/libero_long_suite/traces.jsonl
  # one model per variant, the training seeds sharing data and codec (data.codec_seed = the first seed)
  - name: train-full
    run: ivlr-gym train --config {config} --set model.variant=full --set out_dir={runs}/full --seeds 0,1 --resume --no-progress
  - name: train-no_trace
    run: ivlr-gym train --config {config} --set model.variant=no_trace --set out_dir={runs}/no_trace --seeds 0,1 --resume --no-progress
  - name: train-text_only
    run: ivlr-gym train --config {config} --set model.variant=text_only --set out_dir={runs}/text_only --seeds 0 --resume --no-progress
  - name: train-vision_only
    run: ivlr-gym train --config {config} --set model.variant=vision_only --set out_dir={runs}/vision_only --seeds 0 --resume --no-progress
  # Table 3 on the official init states 0-9 of every task (100 episodes a row), last checkpoints,
  # one folder per training seed (`ivlr-gym replicates` pools them)
  - name: eval-full-seed0
    run: ivlr-gym eval --checkpoint {runs}/full/seed0 {official} {ivlr} --out {runs}/eval/full_seed0
  - name: eval-full-seed1
    run: ivlr-gym eval --checkpoint {runs}/full/seed1 {official} {ivlr} --out {runs}/eval/full_seed1
  - name: eval-no_trace-seed0
    run: ivlr-gym eval --checkpoint {runs}/no_trace/seed0 {official} {ivlr} --out {runs}/eval/no_trace_seed0
  - name: eval-no_trace-seed1
    run: ivlr-gym eval --checkpoint {runs}/no_trace/seed1 {official} {ivlr} --out {runs}/eval/no_trace_seed1
  - name: eval-text_only
    run: ivlr-gym eval --checkpoint {runs}/text_only/seed0 {official} {ivlr} --out {runs}/eval/text_only
  - name: eval-vision_only
    run: ivlr-gym eval --checkpoint {runs}/vision_only/seed0 {official} {ivlr} --out {runs}/eval/vision_only
  # the controls, on seed 0 of full: the oracle trace (3 states a task), another task's trace,
  # keyframes removed, the empty trace; random as the floor
  - name: eval-full-oracle
    run: ivlr-gym eval --checkpoint {runs}/full/seed0 {official} --episodes 3 {ivlr} --trace oracle --out {runs}/eval/full_oracle
  - name: eval-full-foreign
    run: ivlr-gym eval --checkpoint {runs}/full/seed0 {official} {ivlr} --stress foreign_trace --out {runs}/eval/full_foreign
  - name: eval-full-no-keyframes
    run: ivlr-gym eval --checkpoint {runs}/full/seed0 {official} {ivlr} --stress trace_mask:rate=1,mode=visual --out {runs}/eval/full_no_keyframes
  - name: eval-full-empty
    run: ivlr-gym eval --checkpoint {runs}/full/seed0 {official} {ivlr} --stress trace_mask:rate=1,mode=stages --out {runs}/eval/full_empty
  - name: eval-full-official-meshes
    run: ivlr-gym eval --checkpoint {runs}/full/seed0 --env IVLR-LiberoLong-v0 --episodes 10 --workers 2 --no-progress {ivlr} --out {runs}/eval/full_official_meshes
  # random acts blind: its row is the official loop's, frames and all
  - name: eval-random
    run: ivlr-gym eval --policy random --env IVLR-LiberoLong-v0 --episodes 10 --workers 2 --no-progress --out {runs}/eval/random
