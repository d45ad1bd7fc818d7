# The paper's Table 1: TWISTER vs TWISTER+SAM (rho 1e-3 on the TSSM's dynamics KL) on the 19 Atari-100k
# games the paper reports, 100k updates after the prefill (400k frames), 100 greedy evaluation
# episodes every 10k of them (the official cadence), 5 seeds.
# All 26 games are available as atari/<Game>.
name: atari100k
agent: twister
tasks: [atari/Alien, atari/Amidar, atari/Assault, atari/Asterix, atari/BankHeist, atari/BattleZone,
        atari/Boxing, atari/DemonAttack, atari/Freeway, atari/Frostbite, atari/Gopher, atari/Hero,
        atari/Jamesbond, atari/Kangaroo, atari/MsPacman, atari/Pong, atari/RoadRunner, atari/Seaquest,
        atari/UpNDown]
seeds: [1, 2, 3, 4, 5]
variants:
  - {name: twister, overrides: {sam.rho: 0.0}}
  - {name: twister_sam, overrides: {sam.rho: 1.0e-3, sam.target: dynamics}}
overrides:
  preset: paper
  steps: 100000
  eval_freq: 10000
  eval_episodes: 100
  checkpoint_freq: 10000
  progress: false
