"""The short corridor (Sutton & Barto, Example 13.1): only a stochastic policy does well."""

import jax
import jax.numpy as jnp
import numpy as np

from pgjax import exact
from pgjax.envs.short_corridor import GOAL, LEFT, RIGHT
from tests import worlds
from tests.worlds import WORLDS

WORLD = WORLDS["ShortCorridor"]
MDP = WORLD.env.tabular(WORLD.params)
OPTIMUM = 2 - np.sqrt(2)  # argmax_p J(p)


def probability_table(p_right):
    """The policy that moves right with probability `p_right` in every state."""
    return jnp.stack([1 - p_right, p_right], axis=-1) * jnp.ones((MDP.start.shape[0], 1))


@jax.jit
def start_values(p_right):
    return jax.vmap(lambda p: exact.start_value(MDP, probability_table(p)))(p_right)


def test_the_three_states_look_the_same():
    observations = np.asarray(MDP.observations)
    assert (observations[:GOAL] == observations[0]).all()


def test_exact_values_match_the_closed_form():
    for p in (0.2, 0.5, 0.8):
        values = np.asarray(exact.state_values(MDP, probability_table(p)))
        v1 = (p - 3) / (p * (1 - p))
        expected = [-2 * (2 - p) / (p * (1 - p)), v1, -1 + (1 - p) * v1, 0.0]
        np.testing.assert_allclose(values, expected, rtol=1e-5)


def test_the_exact_optimum_is_stochastic_at_p_right_0_59():
    grid = jnp.linspace(0.001, 0.999, 999)
    values = np.asarray(start_values(grid))
    best = float(grid[np.argmax(values)])
    assert abs(best - OPTIMUM) < 2e-3
    np.testing.assert_allclose(values.max(), -11.657, atol=2e-3)
    # Nearly deterministic policies, either way, are an order of magnitude worse.
    assert values[[9, -10]].max() < -100  # p = 0.01 and p = 0.99

    features = exact.observation_action_features(MDP)
    policy_fn = exact.softmax_policy(features)
    theta = jnp.array([0.0, np.log(OPTIMUM / (1 - OPTIMUM))], jnp.float32)
    for gradient in (
        exact.autodiff_gradient(MDP, policy_fn, theta),
        exact.theorem_gradient(MDP, policy_fn, theta),
    ):
        np.testing.assert_allclose(gradient, 0.0, atol=1e-4)
    slope = exact.theorem_gradient(MDP, policy_fn, theta - jnp.array([0.0, 1.0]))
    assert slope[RIGHT] > 0 > slope[LEFT]  # below the optimum, ascent raises π(right)


def test_deterministic_policies_never_reach_the_goal():
    params = WORLD.params.replace(max_steps_in_episode=50)
    for p_right in (0.0, 1.0):
        records = worlds.rollout(WORLD, jax.random.key(0), probability_table(p_right), params)
        assert not records["terminated"].any()
        episodes = worlds.first_episodes(records, 1.0)
        np.testing.assert_array_equal(episodes["returns"], -50.0)
    records = worlds.rollout(WORLD, jax.random.key(1), probability_table(OPTIMUM), params)
    episodes = worlds.first_episodes(records, 1.0)
    assert episodes["terminated"].mean() > 0.95
