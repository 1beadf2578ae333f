"""The orthogonal initializer keeps flax's matrices when vmapped over seeds."""

import jax
import jax.numpy as jnp
import numpy as np

from cnap_jax.networks import flax_orthogonal, orthogonal


def test_vmapped_orthogonal_init_equals_flax_one_seed_at_a_time():
    keys = jax.random.split(jax.random.PRNGKey(3), 5)
    vmapped = jax.jit(jax.vmap(lambda key: orthogonal(1.5)(key, (12, 5))))(keys)
    one_at_a_time = jnp.stack([flax_orthogonal(1.5)(key, (12, 5)) for key in keys])
    np.testing.assert_array_equal(vmapped, one_at_a_time)
    gram = jnp.einsum("sij,sik->sjk", vmapped, vmapped)
    np.testing.assert_allclose(gram, np.broadcast_to(1.5**2 * np.eye(5), gram.shape), atol=1e-5)
