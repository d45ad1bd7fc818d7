# The paper's Table 9: TD-MPC2 vs TD-MPC2+SAM on the 11 HumanoidBench tasks (flatwm's offline suite,
# h1hand), 4 seeds, 2M steps. sam.rho=-1 takes the paper's radius per task (Table 4): 1.25e-3, and
# 5e-3 on sit_simple and sit_hard. HumanoidBench's baseline settings come with the suite (no action
# repeat, 1000-step episodes, a 3M-step replay, a termination head).
name: humanoidbench
agent: tdmpc2
tasks: [humanoidbench/h1hand-stand, humanoidbench/h1hand-walk, humanoidbench/h1hand-run,
        humanoidbench/h1hand-stair, humanoidbench/h1hand-crawl, humanoidbench/h1hand-pole,
        humanoidbench/h1hand-hurdle, humanoidbench/h1hand-balance_simple, humanoidbench/h1hand-balance_hard,
        humanoidbench/h1hand-sit_simple, humanoidbench/h1hand-sit_hard]
seeds: [1, 2, 3, 4]
variants:
  - {name: tdmpc2, overrides: {sam.rho: 0.0}}
  - {name: tdmpc2_sam, overrides: {sam.rho: -1.0, sam.target: dynamics}}
overrides:
  model_size: 5
  steps: 2000000
  eval_freq: 50000
  eval_episodes: 10
  checkpoint_freq: 100000
  progress: false
