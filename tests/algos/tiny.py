"""One tiny PPO setting on the short corridor, its trainer and its plain run built once."""

import functools

import jax
import numpy as np

import pgjax
from pgjax.algos import ppo

# 5 updates of 2 envs × 8 steps with a linear policy: cheap to compile, and 5 is not a
# multiple of the chunk sizes the tests use, so a shorter last chunk is always exercised.
CONFIG = ppo.PPOConfig(
    total_timesteps=80,
    num_envs=2,
    num_steps=8,
    num_minibatches=1,
    update_epochs=1,
    network="linear",
)
NUM_SEEDS = 2


@functools.cache
def trainer():
    env, env_params = pgjax.envs.make("ShortCorridor")
    return ppo.make_train(CONFIG, env, env_params)


def keys():
    return jax.random.split(jax.random.key(7), NUM_SEEDS)


@functools.cache
def vmapped_run():
    """``jax.jit(jax.vmap(trainer))(keys)``: the uninterrupted reference."""
    return jax.jit(jax.vmap(trainer()))(keys())


def leaves(tree) -> list:
    """The tree's leaves as numpy arrays, PRNG keys as their raw data."""

    def as_numpy(leaf):
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        return np.asarray(leaf)

    return [as_numpy(leaf) for leaf in jax.tree.leaves(tree)]


def assert_trees_equal(actual, expected) -> None:
    """Bit-for-bit equality (NaN equal to NaN), leaf by leaf."""
    assert jax.tree.structure(actual) == jax.tree.structure(expected)
    for a, b in zip(leaves(actual), leaves(expected), strict=True):
        np.testing.assert_array_equal(a, b)
