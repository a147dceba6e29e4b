"""The generic SmallWorld: a world given only as a table is a gymnax environment that
samples from that table, and its rollouts agree with pgjax.exact on the same table."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnax.environments import environment

from pgjax import exact
from pgjax.envs import SmallWorld, WorldTable
from tests import worlds
from tests.worlds import WORLDS

SE_BOUND = 4.5  # tolerance in standard errors for sampled frequencies and means


class Tiny(SmallWorld):
    """Two live states and a terminal one, defined only by its table.

    Action 0 moves between the live states; action 1 may end the episode (surely from
    state 1). The reward depends on the next state, with Gaussian noise σ = 0.25.
    """

    @property
    def default_params(self) -> environment.EnvParams:
        return environment.EnvParams(max_steps_in_episode=4)

    def table(self, params, state=None) -> WorldTable:
        del params, state
        return WorldTable(
            transitions=np.array(
                [
                    [[0.5, 0.5, 0.0], [0.1, 0.3, 0.6]],
                    [[0.2, 0.8, 0.0], [0.0, 0.0, 1.0]],
                    [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]],
                ]
            ),
            rewards=np.array(
                [
                    [[0.0, 1.0, 2.0], [0.0, 1.0, 5.0]],
                    [[-1.0, 0.0, 0.0], [0.0, 0.0, 3.0]],
                    [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
                ]
            ),
            start=np.array([0.7, 0.3, 0.0]),
            terminal=np.array([False, False, True]),
            discount=0.9,
            observations=np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]),
            reward_noise_std=0.25,
        )


TINY = Tiny()
TINY_WORLD = worlds.World(
    TINY,
    TINY.default_params,
    lambda row: TINY.make_state(jnp.int32(row), jnp.int32(0)),
    (1, 1),
    0,
)
ALL = {"Tiny": TINY_WORLD, **WORLDS}


def test_a_table_is_a_gymnax_environment_with_auto_reset():
    env, params = TINY, TINY.default_params
    assert (env.name, env.num_actions, env.num_states) == ("Tiny", 2, 3)
    assert env.observation_space(params).shape == (2,)
    mdp = env.tabular(params)
    np.testing.assert_allclose(mdp.rewards, [[0.5, 3.3], [-0.2, 3.0], [0.0, 0.0]], atol=1e-6)

    obs, state = env.reset(jax.random.key(0), params)
    assert int(state.time) == 0 and obs.tolist() in ([1.0, 0.0], [0.0, 1.0])
    # From state 1, action 1 surely terminates; gymnax resets and keeps the last observation.
    key = jax.random.key(1)
    obs, state, reward, terminated, truncated, info = env.step(
        key, env.make_state(jnp.int32(1), jnp.int32(2)), 1, params
    )
    assert bool(terminated) and not bool(truncated)
    assert reward.dtype == jnp.float32 and abs(float(reward) - 3.0) < 2.0
    np.testing.assert_array_equal(info["final_observation"], [0.0, 0.0])
    reset_obs, reset_state = env.reset_env(jax.random.split(key)[1], params)
    np.testing.assert_array_equal(obs, reset_obs)
    assert int(state.index) == int(reset_state.index) and int(state.time) == 0
    # Action 0 never terminates: the time limit (4) truncates, then the episode restarts.
    _, state = env.reset(jax.random.key(2), params)
    for t in range(4):
        obs, state, _, terminated, truncated, info = env.step(
            jax.random.key(3 + t), state, 0, params
        )
        assert not bool(terminated) and bool(truncated) == (t == 3)
    assert int(state.time) == 0 and bool(env.state_space(params).contains(state))


@pytest.mark.parametrize("name", list(ALL))
def test_reset_samples_the_start_distribution(name):
    world = ALL[name]
    env, params = world.env, world.params
    start = np.asarray(env.table(params).arrays().start, np.float64)
    n = worlds.NUM_TRANSITION_SAMPLES
    keys = jax.random.split(jax.random.key(6), n)
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    rows = np.asarray(jax.vmap(env.tabular_index)(state))
    np.testing.assert_array_equal(obs, np.asarray(env.table(params).arrays().observations)[rows])
    frequencies = np.bincount(rows, minlength=start.size) / n
    np.testing.assert_array_less(
        np.abs(frequencies - start), SE_BOUND * np.sqrt(start * (1 - start) / n) + 1e-9
    )


@pytest.mark.parametrize("name", list(ALL))
def test_steps_sample_next_states_and_rewards_from_the_table(name):
    """For every live (s, a): s' frequencies within SE of P(·|s, a), the mean reward of
    each observed s' within SE of r(s, a, s'), terminated and observation those of s'."""
    world = ALL[name]
    env, params = world.env, world.params
    table = env.table(params).arrays()
    transitions = np.asarray(table.transitions, np.float64)
    num_states, num_actions = transitions.shape[:2]
    rewards = np.broadcast_to(
        np.asarray(table.rewards, np.float64).reshape(num_states, num_actions, -1),
        transitions.shape,
    )
    live = np.flatnonzero(~np.asarray(table.terminal))
    rows = np.repeat(live, num_actions)
    actions = np.tile(np.arange(num_actions), live.size)
    sample = worlds.transition_sampler(env, world.state_at)
    next_rows, next_obs, sampled, terminated = (
        np.asarray(x)
        for x in sample(jax.random.key(7), params, jnp.asarray(rows), jnp.asarray(actions))
    )
    n = worlds.NUM_TRANSITION_SAMPLES
    expected = transitions[rows, actions]  # [M, S]
    frequencies = np.stack([np.bincount(r, minlength=num_states) / n for r in next_rows])
    se = np.sqrt(expected * (1 - expected) / n)
    np.testing.assert_array_less(np.abs(frequencies - expected), SE_BOUND * se + 1e-9)

    sigma = float(table.reward_noise_std)
    for m, (s, a) in enumerate(zip(rows, actions, strict=True)):
        for s_next in np.unique(next_rows[m]):
            got = sampled[m][next_rows[m] == s_next].astype(np.float64)
            se = sigma / np.sqrt(got.size)
            assert abs(got.mean() - rewards[s, a, s_next]) <= SE_BOUND * se + 1e-6
    np.testing.assert_array_equal(terminated, np.asarray(table.terminal)[next_rows])
    np.testing.assert_array_equal(next_obs, np.asarray(table.observations)[next_rows])


@pytest.mark.parametrize(
    "name", [name for name, world in ALL.items() if world.env.deterministic_transitions]
)
def test_a_world_that_looks_its_moves_up_steps_as_if_it_drew_them(name):
    # the same worlds drawing s' ~ P(·|s, a) from the same keys: the same steps, bit for bit
    world = ALL[name]
    env, params = world.env, world.params
    drawing = copy.copy(env)
    drawing.deterministic_transitions = False
    live = np.flatnonzero(~np.asarray(env.table(params).arrays().terminal))
    rows = jnp.asarray(np.repeat(live, env.num_actions))
    actions = jnp.asarray(np.tile(np.arange(env.num_actions), live.size))
    looked_up, drawn = (
        worlds.transition_sampler(e, world.state_at)(jax.random.key(3), params, rows, actions)
        for e in (env, drawing)
    )
    for a, b in zip(looked_up, drawn, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_reward_noise_has_the_tables_standard_deviation():
    table = TINY.table(TINY.default_params)
    sample = worlds.transition_sampler(TINY, TINY_WORLD.state_at)
    next_rows, _, rewards, _ = (
        np.asarray(x)
        for x in sample(jax.random.key(8), TINY.default_params, jnp.array([0]), jnp.array([1]))
    )
    residuals = rewards[0] - table.rewards[0, 1][next_rows[0]]
    # The sample standard deviation of n Gaussians has standard error ≈ σ / √(2n).
    assert abs(residuals.std() - 0.25) <= SE_BOUND * 0.25 / np.sqrt(2 * residuals.size)


def test_rollouts_of_the_table_give_its_exact_start_value():
    """Mean discounted return of first episodes, under a fixed stochastic policy, within
    SE of exact.start_value on the same table (the time limit rarely binds at 100)."""
    params = TINY.default_params.replace(max_steps_in_episode=100)
    policy = np.array([[0.6, 0.4], [0.7, 0.3], [0.5, 0.5]], np.float32)
    records = worlds.rollout(TINY_WORLD, jax.random.key(9), policy, params)
    episodes = worlds.first_episodes(records, 0.9)
    assert episodes["terminated"].mean() > 0.999
    returns = episodes["returns"][episodes["terminated"]]
    expected = float(exact.start_value(TINY.tabular(params), policy))
    assert abs(returns.mean() - expected) <= SE_BOUND * returns.std() / np.sqrt(returns.size)
