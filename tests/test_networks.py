"""The initializers: orthogonal keeps flax's matrices when vmapped over seeds; the policy head's two inits."""

import jax
import jax.numpy as jnp
import numpy as np

from cnap_jax.agents.networks import PolicyValueHeads, flax_orthogonal, orthogonal


def test_vmapped_orthogonal_init_equals_flax_one_seed_at_a_time():
    keys = jax.random.split(jax.random.PRNGKey(3), 5)
    vmapped = jax.jit(jax.vmap(lambda key: orthogonal(1.5)(key, (12, 5))))(keys)
    one_at_a_time = jnp.stack([flax_orthogonal(1.5)(key, (12, 5)) for key in keys])
    np.testing.assert_array_equal(vmapped, one_at_a_time)
    gram = jnp.einsum("sij,sik->sjk", vmapped, vmapped)
    np.testing.assert_allclose(gram, np.broadcast_to(1.5**2 * np.eye(5), gram.shape), atol=1e-5)


def test_pytorch_policy_head_init_is_torch_linear_s_uniform_and_the_default_is_orthogonal():
    features = jnp.ones((16,))
    pytorch = PolicyValueHeads(1, 400, "pytorch").init(jax.random.PRNGKey(0), features)["params"]["policy"]
    bound = 1 / np.sqrt(16)
    for leaf in (pytorch["kernel"], pytorch["bias"]):
        assert np.abs(leaf).max() <= bound and np.abs(leaf).max() > 0.95 * bound
        np.testing.assert_allclose(np.var(leaf), bound**2 / 3, rtol=0.1)
    ours = PolicyValueHeads(1, 400).init(jax.random.PRNGKey(0), features)["params"]["policy"]
    np.testing.assert_array_equal(ours["bias"], 0)
    np.testing.assert_allclose(ours["kernel"] @ ours["kernel"].T, 0.01**2 * np.eye(16), atol=1e-9)
