# Issue 29's study: TD-MPC2 against TD-MPC2 + SAM on the dynamics loss, online, at the scale two CPU
# cores allow. The tasks are the pilot's (spec-pilot.yaml, pilot.md) by the rule the README fixed
# before the pilot's results: walker-walk and cheetah-run (6 action dimensions each), both at least
# 3x the random policy's final return.
#
# The radius-0 variant and the settings are the pilot's, so its two seed-1 runs are this sweep's and
# are skipped (a run's id is a hash of its resolved config). The arms: the paper's DMC radius 2.5e-5
# and 1e-2 (where the offline study flattens the minimum by tens of percent), SAM on the dynamics
# (consistency) loss only, term mode (only that loss is re-evaluated at w + e). 5 seeds, paired: the
# same seed gives every arm the same initial weights and environment seeds. The runs go task by
# task, seed by seed, so complete seed pairs accumulate. Run from the repository root:
#   flatwm sweep docs/results/online-cpu/spec.yaml --out <runs> --workers 2 --threads 1
name: online-cpu
agent: tdmpc2
tasks: [dmc/walker-walk, dmc/cheetah-run]
seeds: [1, 2, 3, 4, 5]
variants:
  - {name: tdmpc2, overrides: {sam.rho: 0.0}}
  - {name: tdmpc2_sam_2.5e-5, overrides: {sam.rho: 2.5e-5, sam.target: dynamics, sam.mode: term}}
  - {name: tdmpc2_sam_1e-2, overrides: {sam.rho: 1.0e-2, sam.target: dynamics, sam.mode: term}}
overrides:
  model_size: 1
  steps: 10000
  eval_freq: 2000
  eval_first: false
  eval_episodes: 3
  final_eval_episodes: 5
  checkpoint_freq: 1000
  keep_checkpoints: [5000]
  progress: false
