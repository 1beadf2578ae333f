"""`shuffled_minibatches`: every leaf shuffled by the same permutation, cut into minibatches, the remainder left out."""

import jax
import jax.numpy as jnp
import numpy as np

from cnap_jax.training.records import shuffled_minibatches


def test_minibatches_take_distinct_rows_in_one_order_for_every_leaf():
    batch = {"index": jnp.arange(10), "pairs": jnp.arange(20).reshape(10, 2)}
    minibatches = shuffled_minibatches(jax.random.key(0), batch, 3, 3)
    assert minibatches["index"].shape == (3, 3) and minibatches["pairs"].shape == (3, 3, 2)
    taken = np.asarray(minibatches["index"]).ravel()
    assert len(set(taken.tolist())) == 9, "nine distinct rows; one of the ten is left out"
    np.testing.assert_array_equal(np.asarray(minibatches["pairs"]).reshape(9, 2), np.asarray(batch["pairs"])[taken])
    assert not np.array_equal(taken, np.sort(taken)), "shuffled"
