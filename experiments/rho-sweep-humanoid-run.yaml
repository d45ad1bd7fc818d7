# The paper's Table 5: TD-MPC2+SAM return vs radius on humanoid-run, 4 seeds, 2M steps.
name: rho-sweep-humanoid-run
agent: tdmpc2
tasks: [dmc/humanoid-run]
seeds: [1, 2, 3, 4]
variants:
  - {name: tdmpc2_sam, overrides: {sam.target: dynamics}}
grid:
  sam.rho: [1.0e-3, 5.0e-6, 5.0e-7, 1.0e-7, 5.0e-8, 1.0e-8]
overrides:
  model_size: 5
  steps: 2000000
  eval_freq: 50000
  checkpoint_freq: 100000
  progress: false
