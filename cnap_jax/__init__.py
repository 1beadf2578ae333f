"""Continuous Neural Algorithmic Planners (CNAP) in JAX/Flax."""
