"""learner.permutation is jax.random.permutation, element for element, only faster."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pgjax.algos import learner


@pytest.mark.parametrize("n", [1, 2, 7, 128, 512, 1000, 1625, 1626, (1 << 16) + 1])
def test_the_same_permutation_as_jax_for_the_same_key(n):
    keys = jax.random.split(jax.random.key(n), 3)

    @jax.jit  # both in one program per n (integers: no rounding to differ)
    def both(keys):
        return (
            jax.vmap(lambda k: learner.permutation(k, n))(keys),
            jax.vmap(lambda k: jax.random.permutation(k, n))(keys),
        )

    ours, theirs = both(keys)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs))


def test_the_same_permutation_for_raw_uint32_keys():
    key = jax.random.PRNGKey(3)
    ours = jax.jit(learner.permutation, static_argnums=1)(key, 300)  # one program, not op by op
    theirs = jax.jit(jax.random.permutation, static_argnums=1)(key, 300)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs))


def test_stable_argsort_breaks_ties_by_position():
    rng = np.random.default_rng(0)
    stable_argsort = jax.jit(learner.stable_argsort)  # one program per size, not op by op
    for size, high in [(6, 3), (512, 40), (1000, 2**32), (1 << 16, 7)]:
        keys = rng.integers(0, high, size, dtype=np.uint64).astype(np.uint32)
        np.testing.assert_array_equal(
            np.asarray(stable_argsort(jnp.asarray(keys))), np.argsort(keys, kind="stable")
        )
    top = np.array([2**32 - 1, 0, 2**32 - 1, 2**31], np.uint32)  # the extremes of uint32
    np.testing.assert_array_equal(
        np.asarray(stable_argsort(jnp.asarray(top))), np.argsort(top, kind="stable")
    )


@pytest.mark.parametrize(
    "keys",
    [jnp.zeros((2, 3), jnp.uint32), jnp.zeros(4, jnp.int32), jnp.zeros((1 << 16) + 1, jnp.uint32)],
)
def test_stable_argsort_refuses_keys_it_cannot_pack(keys):
    with pytest.raises(ValueError, match="`keys` must be 1-D uint32 of length"):
        learner.stable_argsort(keys)
