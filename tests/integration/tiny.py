"""A TD-MPC2 small enough to train in seconds, for the integration tests (a module of its own
name: the unit tests' conftest would shadow one imported from ``conftest``)."""

# model_size 1 narrowed, MPPI and batches shrunk; seeding one 500-step episode, as few as training allows
TINY_TDMPC2 = {
    "model_size": 1,
    "latent_dim": 16,
    "mlp_dim": 32,
    "enc_dim": 32,
    "num_samples": 32,
    "num_elites": 4,
    "num_pi_trajs": 4,
    "iterations": 1,
    "batch_size": 16,
    "seed_steps": 500,
    "steps": 1000,
    "progress": False,
}
