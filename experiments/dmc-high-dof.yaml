# The paper's Table 10: TD-MPC2 vs TD-MPC2+SAM (rho 2.5e-5, Table 4) on high-DoF DMC, 4 seeds, 2M steps.
name: dmc-high-dof
agent: tdmpc2
tasks: [dmc/humanoid-run, dmc/humanoid-walk, dmc/dog-run, dmc/dog-walk, dmc/dog-trot]
seeds: [1, 2, 3, 4]
variants:
  - {name: tdmpc2, overrides: {sam.rho: 0.0}}
  - {name: tdmpc2_sam, overrides: {sam.rho: 2.5e-5, sam.target: dynamics}}
overrides:
  model_size: 5
  steps: 2000000
  eval_freq: 50000
  eval_episodes: 10
  checkpoint_freq: 100000
  progress: false
