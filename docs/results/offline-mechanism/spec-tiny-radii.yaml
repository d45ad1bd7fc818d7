# Issue 28, item 3: the paper's smallest radii (its Table 5 goes down to 1e-8) offline, against radius 0
# and against the float noise of the same update (spec-tiny-radii-noise.yaml). Walker-run, random-action
# data, the 1,500-update design of spec.yaml otherwise. Run from the repository root (or a worktree):
#   flatwm sweep docs/results/offline-mechanism/spec-tiny-radii.yaml --out <runs> --workers 2 --threads 1
name: offline-tiny-radii
command: offline
agent: tdmpc2
tasks: [dmc/walker-run]
seeds: [1, 2, 3]
grid:
  dataset: [random]
  sam.rho: [0.0, 1.0e-8, 5.0e-7, 5.0e-6]
overrides:
  data_dir: docs/results/offline-mechanism/data
  heldout_episodes: 2
  model_size: 1
  batch_size: 64
  updates: 1500
  log_freq: 250
  metric_windows: 1024
  curvature_windows: 512
  lanczos_iter: 40
  r1_radii: [1.0e-3, 1.0e-2]
  progress: false
