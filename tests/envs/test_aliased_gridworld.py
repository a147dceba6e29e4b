"""The aliased gridworld (Silver, UCL RL course (2015), lecture 7 "Policy Gradient"): the
grey cells need a stochastic policy."""

import jax
import jax.numpy as jnp
import numpy as np

from pgjax import exact
from pgjax.envs.aliased_gridworld import EAST, GREY_CELLS, NORTH, SOUTH, WEST
from tests import worlds
from tests.worlds import WORLDS

WORLD = WORLDS["AliasedGridworld"]
MDP = WORLD.env.tabular(WORLD.params)
SE_BOUND = 4.5


def grey_policy(p_east):
    """E from cell 0, S into the gold from cell 2, W from cell 4; E with probability
    `p_east` in both grey cells (they look the same, so they must share it)."""
    table = jnp.zeros((8, 4)).at[0, EAST].set(1.0).at[2, SOUTH].set(1.0).at[4, WEST].set(1.0)
    grey = jnp.zeros(4).at[EAST].set(p_east).at[WEST].set(1 - p_east)
    table = table.at[jnp.array(GREY_CELLS)].set(grey)
    return table.at[5:].set(0.25)  # terminal rows: never used


def test_the_grey_cells_look_the_same_and_nothing_else_does():
    observations = [tuple(o) for o in np.asarray(MDP.observations)[:5]]
    assert observations[1] == observations[3] == (1, 0, 1, 0)  # walls N and S
    assert len({observations[i] for i in (0, 1, 2, 4)}) == 4


def test_walls_in_the_observation_are_walls_in_the_dynamics():
    transitions = np.asarray(MDP.transitions)
    for cell in range(5):
        walls = np.asarray(MDP.observations[cell])
        for action in (NORTH, EAST, SOUTH, WEST):
            assert (transitions[cell, action, cell] == 1.0) == bool(walls[action])


def test_an_always_east_policy_misses_the_gold_from_the_right_half():
    records = worlds.rollout(WORLD, jax.random.key(0), grey_policy(1.0))
    episodes = worlds.first_episodes(records, 1.0)
    reached = episodes["terminated"] & (episodes["final_reward"] == 1.0)
    right_half = episodes["start"] >= 3
    assert not reached[right_half].any()  # shuttles 3 ⇄ 4 until the time limit
    assert reached[~right_half].all()
    se = np.sqrt(0.6 * 0.4 / reached.size)
    assert abs(reached.mean() - 0.6) <= SE_BOUND * se


def test_a_fifty_fifty_policy_reaches_the_gold_in_a_few_steps():
    records = worlds.rollout(WORLD, jax.random.key(1), grey_policy(0.5))
    episodes = worlds.first_episodes(records, 1.0)
    assert (episodes["terminated"] & (episodes["final_reward"] == 1.0)).all()
    undiscounted = MDP._replace(discount=jnp.asarray(1.0))
    expected_length = float(exact.discounted_visitation(undiscounted, grey_policy(0.5)).sum())
    np.testing.assert_allclose(expected_length, 3.8, rtol=1e-5)
    lengths = episodes["length"]
    se = lengths.std() / np.sqrt(lengths.size)
    assert abs(lengths.mean() - expected_length) <= SE_BOUND * se


def test_the_exact_best_grey_probability_is_one_half():
    grid = jnp.linspace(0.0, 1.0, 101)
    # jitted: one program for the 101 policies (an eager vmap compiles each of its ops)
    values = np.asarray(jax.jit(jax.vmap(lambda p: exact.start_value(MDP, grey_policy(p))))(grid))
    assert float(grid[np.argmax(values)]) == 0.5
    np.testing.assert_allclose(values[[0, -1]], (0.81 + 0.9 + 1.0) / 5, rtol=1e-5)
    assert values[50] > values[0] + 0.2
