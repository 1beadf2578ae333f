"""Training: the jitted PPO loop and what it needs (losses, normalization, parallel runs, checkpoints, logs)."""
