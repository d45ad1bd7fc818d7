"""Replay reacher-easy's resets in cpu-mini's order (evaluation at step 0, random episodes 0 and
1, the planned episode 2, evaluation at step 1,500) from each run's seed: each episode's target
and where the fingertip starts, and the two random-action episodes' returns, to compare with
train.csv (the task's generator is used by resets only, the loop's by the random actions).

    PYTHONPATH=src python docs/results/cpu-mini/reacher_resets.py   # about 20 s on one core
"""

import numpy as np
import torch

from flatwm.envs import make

for seed in (1, 2, 3):
    env = make("dmc/reacher-easy", seed)
    rng = np.random.default_rng(seed)  # the training loop's generator: the random actions
    for kind in ("evaluation at step 0", "episode 0", "episode 1", "episode 2", "evaluation at step 1500"):
        env.reset()
        physics = env._env.physics
        target = physics.named.data.geom_xpos["target"][:2].copy()
        start = float(physics.finger_to_target_dist())
        line = f"seed {seed}, {kind}: target {np.round(target, 3).tolist()}, fingertip starts {start:.3f} from it"
        if kind in ("episode 0", "episode 1"):
            ret, done = 0.0, False
            while not done:
                action = torch.from_numpy(rng.uniform(-1.0, 1.0, env.action_dim).astype(np.float32))
                _, reward, done, _ = env.step(action)
                ret += reward
            line += f", random-action return {ret:.0f}"
        print(line)
    env.close()
