# TD-MPC2 vs TD-MPC2+SAM on two easy DMC tasks, 3 seeds, a small model and a short budget:
# a real study that a 2-core laptop finishes in about 80 minutes (flatwm sweep experiments/cpu-mini.yaml).
# Planning dominates on CPU (about 0.3 s per MPPI plan at model size 1 on one thread, 150 s per
# 500-step evaluation episode), so the budget is 1,000 random seed steps (then TD-MPC2's 1,000
# pretraining updates) and 500 planned steps, with one evaluation episode at steps 0 and 1,500.
name: cpu-mini
agent: tdmpc2
tasks: [dmc/cartpole-swingup, dmc/reacher-easy]
seeds: [1, 2, 3]
variants:
  - {name: tdmpc2, overrides: {sam.rho: 0.0}}
  - {name: tdmpc2_sam, overrides: {sam.rho: 2.5e-5, sam.target: dynamics}}
overrides:
  model_size: 1
  steps: 1500
  seed_steps: 1000
  eval_freq: 1500
  eval_episodes: 1
  checkpoint_freq: 1000
  progress: false
