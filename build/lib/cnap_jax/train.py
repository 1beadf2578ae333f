"""`python -m cnap_jax.train`: the training command (`cnap_jax.cli`); the loop is `cnap_jax.training.loop`."""

from cnap_jax.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
