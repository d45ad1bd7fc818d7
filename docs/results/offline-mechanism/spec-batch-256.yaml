# Issue 28, item 2: one cell at the official batch size, beside the batch-64 study. Walker-run,
# random-action data, radii 0, 1.25e-3 and 1e-2, 3 seeds, the 3,000-update design of
# spec-walker-3000.yaml otherwise (about 4x the compute of a batch-64 update).
#   flatwm sweep docs/results/offline-mechanism/spec-batch-256.yaml --out <runs> --workers 2 --threads 1
name: offline-batch-256
command: offline
agent: tdmpc2
tasks: [dmc/walker-run]
seeds: [1, 2, 3]
grid:
  dataset: [random]
  sam.rho: [0.0, 1.25e-3, 1.0e-2]
overrides:
  data_dir: docs/results/offline-mechanism/data
  heldout_episodes: 2
  model_size: 1
  batch_size: 256
  updates: 3000
  log_freq: 250
  metric_windows: 1024
  curvature_windows: 512
  lanczos_iter: 40
  r1_radii: [1.0e-3, 1.0e-2]
  progress: false
