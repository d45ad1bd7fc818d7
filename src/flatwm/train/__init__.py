"""The online training loop, evaluation, checkpoints and logs."""
