"""Continuous Neural Algorithmic Planners (CNAP) in JAX/Flax."""


def __getattr__(name: str):
    # Lazy, so that `import cnap_jax.config` does not pull in jax, brax and MuJoCo.
    if name == "load_policy":
        from cnap_jax.runs.trained import load_policy

        return load_policy
    raise AttributeError(f"module 'cnap_jax' has no attribute {name!r}")
