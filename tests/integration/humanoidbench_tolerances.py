"""How close flatwm's HumanoidBench rollouts must come to the official golden ones: a plain module,
so that the docs' test reads them without the humanoid extra installed."""

# returns within RETURN_TOL (relative), termination within STEP_TOL steps (docs/humanoidbench.md)
RETURN_TOL, STEP_TOL = 0.05, 4
# hurdle multiplies its reward by 0.1 on each step the robot touches a barrier: a touch a step earlier
# or later there moves a 120-step return by several percent (h1hand fixed: +5.3%, touching from step 51)
CONTACT_DISCOUNTED = {"hurdle": 0.10}
