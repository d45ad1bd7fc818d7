# Issue 29, "add 1.25e-3 if the budget allows": the fourth arm, radius 1.25e-3 (the paper's
# HumanoidBench radius), on spec.yaml's tasks, seeds and settings. It runs after spec.yaml's 30 runs
# and pairs with their radius-0 runs. A sweep name of its own keeps its runs in a folder of their own,
# out of the main study's report and its family of tests (the four arms together: flatwm report
# <runs>/online-cpu <runs>/online-cpu-extra):
#   flatwm sweep docs/results/online-cpu/spec-extra.yaml --out <runs> --workers 2 --threads 1
name: online-cpu-extra
agent: tdmpc2
tasks: [dmc/walker-walk, dmc/cheetah-run]
seeds: [1, 2, 3, 4, 5]
variants:
  - {name: tdmpc2_sam_1.25e-3, overrides: {sam.rho: 1.25e-3, sam.target: dynamics, sam.mode: term}}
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
