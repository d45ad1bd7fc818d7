# TD-MPC2 vs TD-MPC2+SAM on two easy DMC tasks, 3 seeds, a small model and a short budget:
# a real study that a 2-core laptop finishes in a few hours (flatwm sweep experiments/cpu-mini.yaml).
name: cpu-mini
agent: tdmpc2
tasks: [dmc/cartpole-swingup, dmc/reacher-easy]
seeds: [1, 2, 3]
variants:
  - {name: tdmpc2, overrides: {sam.rho: 0.0}}
  - {name: tdmpc2_sam, overrides: {sam.rho: 2.5e-5, sam.target: dynamics}}
overrides:
  model_size: 1
  steps: 3000
  seed_steps: 1000
  eval_freq: 1000
  eval_episodes: 2
  checkpoint_freq: 1000
  progress: false
