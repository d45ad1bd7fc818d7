# The float noise floor beside spec-tiny-radii.yaml: radius 0 again with two threads (against one: the
# threads' noise) and with two threads and the fused CPU kernels off (against two threads, kernels on:
# the kernels' noise). A deterministic rerun is bit-identical, so it has no noise to show. Same design.
#   flatwm sweep docs/results/offline-mechanism/spec-tiny-radii-noise.yaml --out <runs> --workers 2 --threads 1
name: offline-tiny-radii-noise
command: offline
agent: tdmpc2
tasks: [dmc/walker-run]
seeds: [1, 2, 3]
grid:
  dataset: [random]
  cpu_kernels: [true, false]
overrides:
  threads: 2
  sam.rho: 0.0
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
