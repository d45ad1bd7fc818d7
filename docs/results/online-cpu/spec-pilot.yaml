# Issue 29's pilot: which DeepMind Control tasks a size-1 TD-MPC2 learns clearly (final evaluation
# return at least 3x the uniform random policy's) within a budget two CPU cores allow, and what each
# part of a run costs (seeding, online steps, evaluation), to plan the study from.
#
# Its runs are the study's own radius-0, seed-1 runs: the same sweep name, variant name and settings
# give the same run ids (a run's id is a hash of its resolved config), so the study's sweep
# (spec.yaml, written from this pilot) skips the pilot's runs of the tasks it keeps.
#
# Official settings (batch 256, seeding max(1000, 5 x 500) = 2,500 random steps and as many
# pretraining updates) but for the budget: 10,000 agent steps (20,000 environment steps at action
# repeat 2); an evaluation every 2,000 steps (5 points, none at step 0), 3 episodes each and 5 at the
# end (final_eval_episodes); a checkpoint every 1,000 steps (a killed run loses at most that), a copy
# kept at step 5,000 for the diagnosis at two points. Run from the repository root:
#   flatwm sweep docs/results/online-cpu/spec-pilot.yaml --out <runs> --workers 2 --threads 1
# and the random policy's return on each task (uniform actions, 5 episodes):
#   flatwm collect task=<task> behaviour=random episodes=5 seed=0 data_dir=<runs>/random-policy
name: online-cpu
agent: tdmpc2
tasks: [dmc/walker-walk, dmc/cheetah-run, dmc/finger-spin]
seeds: [1]
variants:
  - {name: tdmpc2, overrides: {sam.rho: 0.0}}
overrides:
  model_size: 1
  steps: 10000
  eval_freq: 2000
  eval_first: false
  eval_episodes: 3
  final_eval_episodes: 5
  checkpoint_freq: 1000
  keep_checkpoints: [5000]
  progress: false
