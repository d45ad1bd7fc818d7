# The offline mechanism study (issue 12), walker-run again for twice as many updates: at 1,500
# its held-out loss was still falling (6% in the last 250 updates at radius 0), so these runs
# check where it flattens and whether the radius comparisons change there. The grid of
# spec.yaml and spec-planned.yaml on walker-run alone, both datasets, 3,000 updates from the
# start. (With the 1,500-update runs' checkpoints at hand, `continues: offline` would start each
# run from its 1,500-update run instead and give the same run; the committed runs keep no
# checkpoints, so these were trained from the start.) Run from the repository root:
#   flatwm sweep docs/results/offline-mechanism/spec-walker-3000.yaml --out docs/results/offline-mechanism/runs
name: offline-walker-3000
command: offline
agent: tdmpc2
tasks: [dmc/walker-run]
seeds: [1, 2, 3]
grid:
  dataset: [random, planner]
  sam.rho: [0.0, 2.5e-5, 2.5e-4, 1.25e-3, 1.0e-2, 1.0e-1]
overrides:
  data_dir: docs/results/offline-mechanism/data
  heldout_episodes: 2
  model_size: 1
  batch_size: 64
  updates: 3000
  log_freq: 250
  metric_windows: 1024
  curvature_windows: 512
  lanczos_iter: 40
  r1_radii: [1.0e-3, 1.0e-2]
  progress: false
