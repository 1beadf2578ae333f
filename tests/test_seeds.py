"""`vmap_seeds`: one seed unbatched, two or more under jax.vmap, the same results either way."""

import jax
import numpy as np

from cnap_jax.training.seeds import vmap_seeds


def test_vmap_seeds_equals_vmap_for_one_and_two_seeds(tiny_mountaincar_run):
    trainer, (state, _) = tiny_mountaincar_run
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    one, _ = jax.jit(vmap_seeds(trainer.train))(keys[:1])
    assert all(leaf.shape[0] == 1 for leaf in jax.tree.leaves(one))
    for a, b in zip(jax.tree.leaves(one.params), jax.tree.leaves(state.params)):
        np.testing.assert_allclose(a[0], b[0], rtol=1e-5, atol=1e-6)
    # Two seeds are jax.vmap's program itself (traced, not compiled again: the fixture ran it).
    assert str(jax.make_jaxpr(vmap_seeds(trainer.train))(keys)) == str(jax.make_jaxpr(jax.vmap(trainer.train))(keys))
