# The paper's Table 7: where SAM is applied inside TD-MPC2, on humanoid-run, 4 seeds, 2M steps.
name: attachment-humanoid-run
agent: tdmpc2
tasks: [dmc/humanoid-run]
seeds: [1, 2, 3, 4]
variants:
  - {name: none, overrides: {sam.rho: 0.0}}
  - {name: dynamics, overrides: {sam.rho: 2.5e-5, sam.target: dynamics}}
  - {name: reward_value, overrides: {sam.rho: 2.5e-5, sam.target: reward_value}}
  - {name: policy, overrides: {sam.rho: 2.5e-5, sam.target: policy}}
overrides:
  model_size: 5
  steps: 2000000
  eval_freq: 50000
  checkpoint_freq: 100000
  progress: false
