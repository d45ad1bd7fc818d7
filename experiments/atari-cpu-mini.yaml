# TWISTER vs TWISTER+SAM at the tiny preset on two Atari games, 2 seeds, 5k steps: the Atari
# pipeline end to end on a 2-core machine (about 1 h per run; flatwm sweep experiments/atari-cpu-mini.yaml).
name: atari-cpu-mini
agent: twister
tasks: [atari/Pong, atari/Breakout]
seeds: [1, 2]
variants:
  - {name: twister, overrides: {sam.rho: 0.0}}
  - {name: twister_sam, overrides: {sam.rho: 1.0e-3, sam.target: dynamics}}
overrides:
  preset: tiny
  steps: 5000
  eval_freq: 5000
  eval_episodes: 5
  checkpoint_freq: 1000
  progress: false
