# Issue 29's pilot: which DeepMind Control tasks a size-1 TD-MPC2 learns clearly (final evaluation
# return at least 3x the uniform random policy's) within a budget two CPU cores allow, and what each
# part of a run costs (seeding, online steps, evaluation), to plan the study from. Radius 0, seed 1,
# official settings (batch 256) but for the budget: 10,000 agent steps (20,000 environment steps at
# action repeat 2), an evaluation of 3 episodes every 2,500 steps. Run from the repository root:
#   flatwm sweep docs/results/online-cpu/spec-pilot.yaml --out <runs> --workers 2 --threads 1
# and the random policy's return on each task (uniform actions, 5 episodes):
#   flatwm collect task=<task> behaviour=random episodes=5 seed=0 data_dir=<runs>/random-policy
name: online-pilot
agent: tdmpc2
tasks: [dmc/walker-walk, dmc/cheetah-run, dmc/finger-spin]
seeds: [1]
variants:
  - {name: tdmpc2, overrides: {sam.rho: 0.0}}
overrides:
  model_size: 1
  steps: 10000
  eval_freq: 2500
  eval_episodes: 3
  checkpoint_freq: 2500
  keep_checkpoints: [5000]
  progress: false
