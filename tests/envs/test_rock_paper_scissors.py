"""Rock–paper–scissors: the best responder beats every deterministic policy, not uniform play."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pgjax import exact
from pgjax.envs.rock_paper_scissors import PAPER, PAYOFF
from tests import worlds
from tests.worlds import BEST_RESPONDING_RPS, WORLDS

WORLD = WORLDS["RockPaperScissors"]
SE_BOUND = 4.5


def test_the_best_responder_has_no_tabular_mdp():
    with pytest.raises(ValueError, match="best-responding"):
        WORLD.env.tabular(BEST_RESPONDING_RPS)


def test_exact_values_against_the_fixed_opponent():
    mdp = WORLD.env.tabular(WORLD.params)
    strategy = np.asarray(WORLD.params.opponent_strategy)
    for move in range(3):
        always = jax.nn.one_hot(jnp.full(4, move), 3)
        np.testing.assert_allclose(
            exact.average_reward(mdp, always), PAYOFF[move] @ strategy, atol=1e-6
        )
    always_paper = jax.nn.one_hot(jnp.full(4, PAPER), 3)
    np.testing.assert_allclose(exact.average_reward(mdp, always_paper), 0.25, atol=1e-6)
    np.testing.assert_allclose(
        exact.average_reward(mdp, worlds.uniform_policy(mdp)), 0.0, atol=1e-6
    )
    d = exact.stationary_distribution(mdp, always_paper)
    np.testing.assert_allclose(d, np.concatenate([[0.0], strategy]), atol=1e-6)


def test_every_deterministic_policy_loses_to_the_best_responder():
    """All 3⁴ maps from what the agent sees to a move, each played by ~25 environments."""
    tables = np.array([np.eye(3)[list(moves)] for moves in itertools.product(range(3), repeat=4)])
    assignment = np.arange(worlds.NUM_ENVS) % len(tables)
    records = worlds.rollout(WORLD, jax.random.key(0), tables[assignment], BEST_RESPONDING_RPS)
    per_env = records["reward"].mean(axis=0)
    per_policy = np.array([per_env[assignment == i].mean() for i in range(len(tables))])
    assert per_policy.max() < -0.8


def test_uniform_play_breaks_even_against_the_best_responder():
    mdp = WORLD.env.tabular(WORLD.params)
    records = worlds.rollout(
        WORLD, jax.random.key(1), worlds.uniform_policy(mdp), BEST_RESPONDING_RPS
    )
    rewards = records["reward"]
    # Each reward has mean 0 and variance 2/3 given the past, whatever the opponent does.
    se = np.sqrt(2 / 3 / rewards.size)
    assert abs(rewards.mean()) <= SE_BOUND * se
