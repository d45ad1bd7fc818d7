# The offline mechanism study (issue 12), its planned-data half: the same grid as spec.yaml on
# the planner datasets (data/<task>/planner.pt, collected after spec.yaml ran; see README.md).
# Run from the repository root:
#   flatwm sweep docs/results/offline-mechanism/spec-planned.yaml --out docs/results/offline-mechanism/runs
name: offline
command: offline
agent: tdmpc2
tasks: [dmc/walker-run, dmc/dog-run, dmc/humanoid-run]
seeds: [1, 2, 3]
grid:
  dataset: [planner]
  sam.rho: [0.0, 2.5e-5, 2.5e-4, 1.25e-3, 1.0e-2, 1.0e-1]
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
