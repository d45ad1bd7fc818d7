# The paper's Table 6: TWISTER+SAM score vs radius on Bank Heist, 5 seeds, 100k steps.
name: rho-sweep-bankheist
agent: twister
tasks: [atari/BankHeist]
seeds: [1, 2, 3, 4, 5]
variants:
  - {name: twister_sam, overrides: {sam.target: dynamics}}
grid:
  sam.rho: [1.0e-1, 1.0e-2, 1.0e-3, 1.0e-4, 1.0e-5]
overrides:
  preset: paper
  steps: 100000
  eval_freq: 10000
  eval_episodes: 100
  checkpoint_freq: 10000
  progress: false
